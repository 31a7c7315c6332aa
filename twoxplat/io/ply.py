"""Gaussian splats as INRIA-3DGS ``.ply`` files (REFERENCE §9.3), readable by INRIA, gsplat, SuperSplat, nerfstudio.

Layout written: ``binary_little_endian``, one ``element vertex``, every property ``float``, in the order
``x y z nx ny nz f_dc_0..2 f_rest_0..R-1 opacity scale_0..2 rot_0..3`` and, with view-dependent opacity,
``opacity_sh_0..M-1`` after them (viewers ignore unknown properties). ``f_rest`` is channel-major (all R
coefficients of band ≥ 1, then G, then B); ``opacity`` is a logit, ``scale_*`` log standard deviations, ``rot_*``
a wxyz quaternion. Two header comments, ``2xplat sh_degree D`` and ``2xplat metadata {json}``, let
:func:`read_ply` restore the true SH degree of a zero-padded file and :attr:`Gaussians.metadata`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData, PlyElement, PlyParseError

from twoxplat.console import warn
from twoxplat.errors import ReconstructionError, bad_input
from twoxplat.gaussians import Gaussians
from twoxplat.io.atomic import atomic_path

LAYOUTS = ("inria", "compact")
_TAG = "2xplat"
_REQUIRED = ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
             "rot_0", "rot_1", "rot_2", "rot_3")  # fmt: skip
#: f_rest counts of SH degrees 0-3 (3 channels × ((D+1)² − 1) coefficients).
_F_REST_DEGREE = {0: 0, 9: 1, 24: 2, 45: 3}


def _property_names(n_rest: int, n_opacity_sh: int) -> list[str]:
    return [
        "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2",
        *(f"f_rest_{i}" for i in range(n_rest)),
        "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
        *(f"opacity_sh_{i}" for i in range(n_opacity_sh)),
    ]  # fmt: skip


def write_ply(
    path: str | os.PathLike,
    gaussians: Gaussians,
    *,
    overwrite: bool = False,
    layout: str = "inria",
    drop_nonfinite: bool = False,
) -> Path:
    """Write ``gaussians`` as an INRIA-layout PLY, atomically; values are stored as float32.

    Args:
        layout: ``"inria"`` zero-pads ``f_rest`` to SH degree 3 (45 values, 62 floats per splat) because INRIA's
            loader asserts that count; ``"compact"`` writes only the ``3((D+1)² − 1)`` coefficients of degree D.
        drop_nonfinite: rows with NaN/Inf are an error unless this is set, then they are dropped with a warning.
    ``opacity`` is written from ``gaussians.opacity_logits`` (for view-dependent opacity, the sphere average
    ``SH_C0·a_0`` that static viewers should use); the coefficients themselves go to ``opacity_sh_*``.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    path = Path(path)
    try:
        metadata = json.dumps(gaussians.metadata)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Gaussians.metadata is not JSON-serialisable: {exc}") from None

    def f32(t: torch.Tensor) -> torch.Tensor:
        return t.detach().to(device="cpu", dtype=torch.float32)

    n, degree = len(gaussians), gaussians.sh_degree
    coeffs = 16 if layout == "inria" else (degree + 1) ** 2
    sh = torch.zeros(n, coeffs, 3)
    sh[:, : gaussians.sh.shape[1]] = f32(gaussians.sh)
    columns = [
        f32(gaussians.means), torch.zeros(n, 3), sh[:, 0], sh[:, 1:].permute(0, 2, 1).reshape(n, 3 * (coeffs - 1)),
        f32(gaussians.opacity_logits)[:, None], f32(gaussians.log_scales), f32(gaussians.quats),
    ]
    n_opacity_sh = 0
    if gaussians.opacity_sh is not None:
        columns.append(f32(gaussians.opacity_sh))
        n_opacity_sh = gaussians.opacity_sh.shape[1]
    rows = torch.cat(columns, dim=1).numpy()

    finite = np.isfinite(rows).all(axis=1)
    if not finite.all():
        bad = int((~finite).sum())
        if not drop_nonfinite:
            raise ReconstructionError(
                f"{path}: {bad} of {n} Gaussians have NaN/Inf values; refusing to write them (drop_nonfinite=True "
                "drops those rows)"
            )
        warn(f"{path}: dropped {bad} of {n} Gaussians with NaN/Inf values")
        rows = rows[finite]

    names = _property_names(3 * (coeffs - 1), n_opacity_sh)
    vertices = np.ascontiguousarray(rows, dtype="<f4").view([(name, "<f4") for name in names])[:, 0]
    ply = PlyData(
        [PlyElement.describe(vertices, "vertex")],
        byte_order="<",
        comments=[f"{_TAG} sh_degree {degree}", f"{_TAG} metadata {metadata}"],
    )
    with atomic_path(path, overwrite=overwrite) as tmp:
        ply.write(str(tmp))
    return path


def read_ply(path: str | os.PathLike, *, allow_empty: bool = False) -> Gaussians:
    """Read a 3DGS PLY (ours or another tool's) into float32 :class:`Gaussians`.

    Properties are found by name, numbered ones ordered by their numeric suffix, so property order and extra
    properties (normals or not, gsplat's 59-float files) do not matter. The SH degree comes from our header comment,
    else from the ``f_rest`` count (0/9/24/45 -> degree 0-3; a zero-padded foreign file stays degree 3).
    Rows that would poison a render (a NaN/Inf in any property read, after conversion to float32, or an all-zero
    quaternion) are dropped with one warning giving the count. Raises :class:`BadInputError` naming the file for a
    missing file, a non-PLY file, missing properties, or, unless ``allow_empty``, no usable Gaussian (zero
    vertices, or every row dropped).
    """
    path = Path(path)
    if not path.is_file():
        raise bad_input(path, "PLY file not found")
    try:
        ply = PlyData.read(str(path))
    except (PlyParseError, ValueError, UnicodeDecodeError, EOFError, OSError) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise bad_input(path, f"not a readable PLY file ({reason})") from None
    elements = [e.name for e in ply.elements]
    if "vertex" not in elements or "chunk" in elements:
        problem = "compressed splat PLY ('chunk' element) is not supported" if "chunk" in elements else (
            f"no 'vertex' element (found: {', '.join(elements) or 'none'})")  # fmt: skip
        raise bad_input(path, problem)
    _warn_trailing_bytes(path, ply)
    vertex = ply["vertex"].data
    props = set(vertex.dtype.names or ())
    missing = [name for name in _REQUIRED if name not in props]
    if missing:
        raise bad_input(path, f"not a Gaussian splat PLY: missing properties {' '.join(missing)}")

    def cols(names: list[str]) -> torch.Tensor:
        with np.errstate(over="ignore"):  # float64 values beyond float32 become Inf: dropped by _usable
            return torch.from_numpy(np.stack([np.asarray(vertex[k], dtype=np.float32) for k in names], axis=1))

    header = _read_comments(path, ply.comments)
    f_rest = _numbered(path, props, "f_rest_")
    if len(f_rest) not in _F_REST_DEGREE:
        raise bad_input(path, f"{len(f_rest)} f_rest properties; expected 0, 9, 24 or 45 (SH degree 0-3)")
    stored = len(f_rest) // 3  # coefficients per channel beyond f_dc
    degree = header.get("sh_degree", _F_REST_DEGREE[len(f_rest)])
    if (degree + 1) ** 2 - 1 > stored:
        raise bad_input(path, f"header says SH degree {degree} but only {len(f_rest)} f_rest values are stored")

    n = len(vertex)
    rest = cols(f_rest).reshape(n, 3, stored).permute(0, 2, 1) if stored else torch.zeros(n, 0, 3)
    sh = torch.cat([cols(["f_dc_0", "f_dc_1", "f_dc_2"])[:, None], rest[:, : (degree + 1) ** 2 - 1]], dim=1)
    opacity_sh_names = _numbered(path, props, "opacity_sh_")
    gaussians = Gaussians(
        means=cols(["x", "y", "z"]),
        quats=cols(["rot_0", "rot_1", "rot_2", "rot_3"]),
        log_scales=cols(["scale_0", "scale_1", "scale_2"]),
        opacity_logits=cols(["opacity"])[:, 0],
        sh=sh.contiguous(),
        opacity_sh=cols(opacity_sh_names) if opacity_sh_names else None,
        metadata=header.get("metadata", {}),
    )
    return _usable(path, gaussians, allow_empty)


def _warn_trailing_bytes(path: Path, ply: PlyData) -> None:
    """Warn when a binary file holds more data than its header announces (an understated vertex count: the rows
    past it are not read)."""
    if ply.text or any(e.data.dtype.hasobject for e in ply.elements):  # text, or list properties: no fixed size
        return
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    end = head.find(b"end_header")
    if end < 0:
        return
    start = head.index(b"\n", end) + 1
    extra = path.stat().st_size - start - sum(e.data.nbytes for e in ply.elements)
    if extra > 0:
        warn(f"{path}: {extra} bytes after the {len(ply['vertex'].data)} vertices its header announces are not read "
             "(is the vertex count in the header too small?)")


def _usable(path: Path, g: Gaussians, allow_empty: bool) -> Gaussians:
    """``g`` without rows holding NaN/Inf or an all-zero quaternion (one NaN renders a black image; a zero
    quaternion has no rotation); refuses a file left without Gaussians unless ``allow_empty``."""
    n = len(g)
    values = [g.means, g.quats, g.log_scales, g.opacity_logits[:, None], g.sh.flatten(1)]
    if g.opacity_sh is not None:
        values.append(g.opacity_sh)
    keep = torch.cat(values, dim=1).isfinite().all(dim=1) & (g.quats != 0).any(dim=1)
    dropped = n - int(keep.sum())
    if (n == 0 or dropped == n) and not allow_empty:
        problem = "no Gaussians (the vertex element is empty)" if n == 0 else (
            f"no usable Gaussian: all {n} have non-finite values or zero quaternions")  # fmt: skip
        raise bad_input(path, problem)
    if dropped:
        warn(f"{path}: dropped {dropped} of {n} Gaussians with non-finite values or zero quaternions")
        g = g.subset(keep)
    return g


def _numbered(path: Path, props: set[str], prefix: str) -> list[str]:
    """``prefix0 .. prefixK-1`` sorted by numeric suffix; a gap in the numbering is an error."""
    indices = sorted(int(p[len(prefix):]) for p in props if p.startswith(prefix) and p[len(prefix):].isdigit())
    if indices != list(range(len(indices))):
        raise bad_input(path, f"{prefix}* properties are not numbered 0..{len(indices) - 1}")
    return [f"{prefix}{i}" for i in indices]


def _read_comments(path: Path, comments: list[str]) -> dict:
    """Our header facts: ``{"sh_degree": int, "metadata": dict}`` (keys absent for other tools' files)."""
    out: dict = {}
    for line in comments:
        key, _, value = line.partition(" ")[2].partition(" ")
        if not line.startswith(f"{_TAG} "):
            continue
        try:
            if key == "sh_degree":
                out[key] = int(value)
                if not 0 <= out[key] <= 3:
                    raise ValueError(f"SH degree {out[key]} outside 0-3")
            elif key == "metadata":
                out[key] = json.loads(value)
        except ValueError as exc:
            raise bad_input(path, f"malformed '{_TAG} {key}' header comment ({exc})") from None
    return out

