"""Gaussian splats as INRIA-3DGS ``.ply`` files (REFERENCE §9.3), readable by INRIA, gsplat, SuperSplat, nerfstudio.

Layout written: ``binary_little_endian``, one ``element vertex``, every property ``float``, in the order
``x y z nx ny nz f_dc_0..2 f_rest_0..R-1 opacity scale_0..2 rot_0..3`` and, with view-dependent opacity,
``opacity_sh_0..M-1`` after them (viewers ignore unknown properties). ``f_rest`` is channel-major (all R
coefficients of band ≥ 1, then G, then B); ``opacity`` is a logit, ``scale_*`` log standard deviations, ``rot_*``
a wxyz quaternion. Two header comments, ``2xplat sh_degree D`` and ``2xplat metadata {json}``, let
:func:`read_ply` restore the true SH degree of a zero-padded file and :attr:`Gaussians.metadata`.

The PLY format itself is read and written here with NumPy structured dtypes (no PLY library): binary little- and
big-endian and ASCII files, any scalar property type, list properties and other elements (faces) beside ``vertex``.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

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
    comments = header_comments(gaussians)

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
    rows = rows[finite_rows(path, rows, drop_nonfinite)]

    names = _property_names(3 * (coeffs - 1), n_opacity_sh)
    with atomic_path(path, overwrite=overwrite) as tmp:
        _write_float_vertices(tmp, comments, names, rows)
    return path


def header_comments(gaussians: Gaussians) -> list[str]:
    """Our two header comments (without ``comment ``): the true SH degree and the metadata as one-line JSON."""
    try:
        metadata = json.dumps(gaussians.metadata)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Gaussians.metadata is not JSON-serialisable: {exc}") from None
    return [f"{_TAG} sh_degree {gaussians.sh_degree}", f"{_TAG} metadata {metadata}"]


def finite_rows(path: Path, rows: np.ndarray, drop_nonfinite: bool) -> np.ndarray:
    """``[N]`` bool mask of the rows of ``rows`` ``[N, C]`` without NaN/Inf, the rule of every Gaussian writer: a
    non-finite row is a :class:`ReconstructionError` unless ``drop_nonfinite``, then it is dropped with a warning."""
    finite = np.isfinite(rows).all(axis=1)
    if not finite.all():
        bad, n = int((~finite).sum()), len(rows)
        if not drop_nonfinite:
            raise ReconstructionError(
                f"{path}: {bad} of {n} Gaussians have NaN/Inf values; refusing to write them (drop_nonfinite=True "
                "drops those rows)"
            )
        warn(f"{path}: dropped {bad} of {n} Gaussians with NaN/Inf values")
    return finite


def _write_float_vertices(path: Path, comments: list[str], names: list[str], rows: np.ndarray) -> None:
    """A binary little-endian PLY of one ``vertex`` element, a ``float`` property per column of ``rows``.

    The header is the one every version of 2xplat wrote: ``ply``, the format line, ``comment`` lines, the element
    and property lines, ``end_header``, each ended by a single LF; the rows follow as packed float32."""
    lines = ["ply", "format binary_little_endian 1.0", *(f"comment {c}" for c in comments),
             f"element vertex {len(rows)}", *(f"property float {name}" for name in names), "end_header"]  # fmt: skip
    if any("\n" in c or "\r" in c for c in comments):
        raise ValueError("a PLY header comment cannot hold a line break")
    body = np.ascontiguousarray(rows, dtype="<f4")
    assert body.ndim == 2 and body.shape[1] == len(names), (body.shape, len(names))
    with open(path, "wb") as f:
        f.write("\n".join(lines).encode("ascii") + b"\n")
        f.write(body.data)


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
    ply = read_ply_elements(path)
    elements = list(ply.elements)
    if "vertex" not in elements or "chunk" in elements:
        problem = ("compressed splat PLY ('chunk' element): make a plain one first with "
                   "2xplat convert FILE -o OUT.ply") if "chunk" in elements else (
            f"no 'vertex' element (found: {', '.join(elements) or 'none'})")  # fmt: skip
        raise bad_input(path, problem)
    _warn_trailing_bytes(path, ply)
    vertex = ply.elements["vertex"]
    props = {name for name, _, _ in vertex.properties}
    missing = [name for name in _REQUIRED if name not in props]
    if missing:
        raise bad_input(path, f"not a Gaussian splat PLY: missing properties {' '.join(missing)}")

    def cols(names: list[str]) -> torch.Tensor:
        lists = [k for k in names if k not in vertex.columns]
        if lists:
            raise bad_input(path, f"vertex property {lists[0]} is a list; a Gaussian splat stores one number there")
        with np.errstate(over="ignore"):  # float64 values beyond float32 become Inf: dropped by usable_gaussians
            return torch.from_numpy(np.stack([np.asarray(vertex.columns[k], dtype=np.float32) for k in names], axis=1))

    header = read_header_comments(path, ply.comments)
    f_rest = _numbered(path, props, "f_rest_")
    if len(f_rest) not in _F_REST_DEGREE:
        raise bad_input(path, f"{len(f_rest)} f_rest properties; expected 0, 9, 24 or 45 (SH degree 0-3)")
    stored = len(f_rest) // 3  # coefficients per channel beyond f_dc
    degree = header.get("sh_degree", _F_REST_DEGREE[len(f_rest)])
    if (degree + 1) ** 2 - 1 > stored:
        raise bad_input(path, f"header says SH degree {degree} but only {len(f_rest)} f_rest values are stored")

    n = vertex.count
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
    return usable_gaussians(path, gaussians, allow_empty)


def read_ply_elements(path: Path) -> _PlyFile:
    """Every element of the PLY file ``path`` (any PLY, not only splats); a missing or malformed file is a
    :class:`BadInputError` naming it."""
    if not path.is_file():
        raise bad_input(path, "PLY file not found")
    try:
        return _read_ply_file(path)
    except (_Unreadable, OSError) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise bad_input(path, f"not a readable PLY file ({reason})") from None


def _warn_trailing_bytes(path: Path, ply: _PlyFile) -> None:
    """Warn when a binary file holds more data than its header announces (an understated vertex count: the rows
    past it are not read)."""
    if ply.text or any(e.lists for e in ply.elements.values()):  # text, or list properties: no fixed size
        return
    if ply.trailing > 0:
        warn(f"{path}: {ply.trailing} bytes after the {ply.elements['vertex'].count} vertices its header announces "
             "are not read (is the vertex count in the header too small?)")


def usable_gaussians(path: Path, g: Gaussians, allow_empty: bool) -> Gaussians:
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


def read_header_comments(path: Path, comments: list[str]) -> dict:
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


# ================================================================================ the PLY format, read with NumPy
#: PLY scalar type names -> NumPy type codes (the numpy codes themselves are accepted too, as plyfile did).
_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2",
    "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8", "b1": "u1", **{c: c for c in ("i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8")},
}  # fmt: skip
_FORMATS = {"ascii": "=", "binary_little_endian": "<", "binary_big_endian": ">"}
#: The header keywords allowed next: at the start, after the format line, after an element line.
_NEXT = {"start": ("format", "comment", "obj_info"), "format": ("element", "comment", "obj_info", "end_header"),
         "element": ("element", "comment", "property", "end_header")}  # fmt: skip


class _Unreadable(ValueError):
    """Why a file is not a PLY file: one line, turned by :func:`read_ply` into a bad-input error naming the file."""


@dataclass
class _Element:
    name: str
    count: int
    #: ``(name, NumPy type code, list-length type code or None)`` in file order.
    properties: list[tuple[str, str, str | None]] = field(default_factory=list)
    #: The values of every scalar property once read (list properties are checked, not kept).
    columns: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def lists(self) -> list[str]:
        return [name for name, _, length in self.properties if length is not None]


@dataclass
class _PlyFile:
    text: bool
    comments: list[str]  # the comments before the first element line
    elements: dict[str, _Element]  # in file order
    trailing: int = 0  # bytes after the last element of a binary file


def _read_ply_file(path: Path) -> _PlyFile:
    """Parse a whole PLY file (header and every element); raises :class:`_Unreadable` saying what is wrong."""
    raw = path.read_bytes()
    fmt, comments, elements, offset = _parse_header(raw)
    ply = _PlyFile(text=fmt == "ascii", comments=comments, elements={e.name: e for e in elements})
    if ply.text:
        _read_text(raw, offset, elements)
    else:
        ply.trailing = len(raw) - _read_binary(raw, offset, _FORMATS[fmt], elements)
    return ply


def _parse_header(raw: bytes) -> tuple[str, list[str], list[_Element], int]:
    """``(format, comments, elements, offset of the data)``. Lines end with LF, CRLF or CR (the one after ``ply``
    sets which); whitespace-only lines are skipped; comments after an element line belong to that element and
    are not returned."""
    if raw[:3] != b"ply":
        raise _Unreadable("line 1: expected 'ply'")
    nl = next((end for end in (b"\r\n", b"\n", b"\r") if raw[3:].startswith(end)), None)
    if nl is None:
        raise _Unreadable("line 1: unexpected characters after 'ply'")
    fmt, comments, elements, state, pos = "", [], [], "start", 3 + len(nl)
    for number in itertools.count(2):
        end = raw.find(nl, pos)
        if end < 0:
            raise _Unreadable(f"line {number}: early end-of-file in the header (no 'end_header' line)")
        try:
            line = raw[pos:end].decode("ascii")
        except UnicodeDecodeError:
            raise _Unreadable(f"line {number}: non-ASCII byte in the header") from None
        pos = end + len(nl)
        if not line:
            raise _Unreadable(f"line {number}: early end-of-file in the header (an empty line)")
        words = line.split()
        if not words:
            continue
        keyword, rest = words[0], line.strip()[len(words[0]) + 1 :]
        if keyword not in _NEXT[state]:
            raise _Unreadable(f"line {number}: expected one of {{{', '.join(_NEXT[state])}}}, found {keyword!r}")
        if keyword == "end_header":
            if line != "end_header":
                raise _Unreadable(f"line {number}: unexpected characters on the 'end_header' line")
            return fmt, comments, elements, pos
        if keyword == "comment" and not elements:
            comments.append(rest)
        elif keyword == "format":
            if len(words) != 3 or words[1] not in _FORMATS or words[2] != "1.0":
                raise _Unreadable(f"line {number}: expected 'format ascii|binary_little_endian|binary_big_endian "
                                  f"1.0', found {line.strip()!r}")  # fmt: skip
            fmt, state = words[1], "format"
        elif keyword == "element":
            count = _count(words[2]) if len(words) == 3 else -1
            if count < 0:
                raise _Unreadable(f"line {number}: expected 'element NAME COUNT' with COUNT ≥ 0, found {line.strip()!r}")
            if any(e.name == words[1] for e in elements):
                raise _Unreadable(f"line {number}: two elements named {words[1]!r}")
            elements.append(_Element(words[1], count))
            state = "element"
        elif keyword == "property":
            elements[-1].properties.append(_parse_property(words, number, elements[-1]))


def _parse_property(words: list[str], number: int, element: _Element) -> tuple[str, str, str | None]:
    """``property TYPE NAME`` or ``property list LENGTH_TYPE TYPE NAME`` -> ``(name, code, length code)``."""
    is_list = len(words) > 1 and words[1] == "list"
    if len(words) != (5 if is_list else 3):
        expected = "property list LENGTH_TYPE TYPE NAME" if is_list else "property TYPE NAME"
        raise _Unreadable(f"line {number}: expected '{expected}', found {' '.join(words)!r}")
    types = words[2:4] if is_list else words[1:2]
    unknown = [t for t in types if t not in _TYPES]
    if unknown:
        raise _Unreadable(f"line {number}: unknown property type {unknown[0]!r}")
    if is_list and _TYPES[types[0]][0] == "f":
        raise _Unreadable(f"line {number}: the length type of a list property must be an integer type")
    name = words[-1]
    if any(p[0] == name for p in element.properties):
        raise _Unreadable(f"line {number}: two properties named {name!r} in element {element.name!r}")
    return (name, _TYPES[types[1]], _TYPES[types[0]]) if is_list else (name, _TYPES[types[0]], None)


def _read_binary(raw: bytes, offset: int, order: str, elements: list[_Element]) -> int:
    """Read every element from ``raw[offset:]``; returns the offset just past the last one."""
    for element in elements:
        if not element.lists:
            dtype = np.dtype([(name, order + code) for name, code, _ in element.properties])
            size = element.count * dtype.itemsize
            if offset + size > len(raw):
                rows = (len(raw) - offset) // dtype.itemsize
                raise _Unreadable(f"element {element.name!r}: early end-of-file ({rows} of {element.count} rows)")
            data = np.frombuffer(raw, dtype, element.count, offset) if size else np.zeros(element.count, dtype)
            element.columns = {name: data[name] for name in dtype.names}
            offset += size
        else:
            offset = _read_binary_lists(raw, offset, order, element)
    return offset


def _read_binary_lists(raw: bytes, offset: int, order: str, element: _Element) -> int:
    """An element with list properties: every row is walked (a list's length is read from the file), unless all
    rows have the lists of the first one (triangle meshes), which is checked in one go."""
    lengths = [] if element.count == 0 else _walk_row(raw, offset, order, element, 0)[1]
    fixed, it = [], iter(lengths)
    for name, code, length_code in element.properties:
        if length_code is None:
            fixed.append((name, order + code))
        else:
            fixed += [(f"{name} length", order + length_code), (name, order + code, (next(it),))]
    dtype = np.dtype(fixed)
    if element.count and offset + element.count * dtype.itemsize <= len(raw):
        data = np.frombuffer(raw, dtype, element.count, offset)
        if all((data[f"{name} length"] == n).all() for name, n in zip(element.lists, lengths)):
            element.columns = {name: data[name] for name, _, length in element.properties if length is None}
            return offset + element.count * dtype.itemsize
    starts = {name: np.empty(element.count, np.int64) for name, _, length in element.properties if length is None}
    for row in range(element.count):
        offset, _, row_starts = _walk_row(raw, offset, order, element, row)
        for name, start in row_starts.items():
            starts[name][row] = start
    buffer = np.frombuffer(raw, np.uint8)
    for name, code, length in element.properties:
        if length is None:
            size = np.dtype(code).itemsize
            picked = buffer[starts[name][:, None] + np.arange(size)]
            element.columns[name] = np.ascontiguousarray(picked).view(order + code)[:, 0]
    return offset


def _walk_row(raw: bytes, offset: int, order: str, element: _Element, row: int):
    """``(offset after row, list lengths, offsets of the scalar values)`` of the row starting at ``offset``."""
    lengths, starts = [], {}
    for name, code, length_code in element.properties:
        if length_code is not None:
            size = np.dtype(length_code).itemsize
            if offset + size > len(raw):
                raise _Unreadable(f"element {element.name!r}: early end-of-file (row {row}, property {name!r})")
            (n,) = struct.unpack_from(order + _STRUCT[length_code], raw, offset)
            if n < 0:
                raise _Unreadable(f"element {element.name!r}: row {row}: negative length of list {name!r}")
            lengths.append(n)
            offset += size
            size = n * np.dtype(code).itemsize
        else:
            starts[name] = offset
            size = np.dtype(code).itemsize
        if offset + size > len(raw):
            raise _Unreadable(f"element {element.name!r}: early end-of-file (row {row}, property {name!r})")
        offset += size
    return offset, lengths, starts


_STRUCT = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I"}


def _read_text(raw: bytes, offset: int, elements: list[_Element]) -> None:
    """Read every element of an ASCII file: one line per row, whitespace-separated values, each list preceded by
    its length; lines after the last element are ignored."""
    try:
        text = raw[offset:].decode("ascii")
    except UnicodeDecodeError:
        raise _Unreadable("non-ASCII byte in the ASCII data") from None
    lines = re.split(r"\r\n|\r|\n", text)
    if lines[-1] == "":
        lines.pop()  # the line break ending the last line
    first = 0
    for element in elements:
        rows = [line.split() for line in lines[first : first + element.count]]
        if len(rows) < element.count:
            raise _Unreadable(f"element {element.name!r}: early end-of-file ({len(rows)} of {element.count} rows)")
        first += element.count
        if not element.lists:  # one value per property: a table
            width = len(element.properties)
            row = next((row for row, fields in enumerate(rows) if len(fields) != width), None)
            if row is not None:
                problem = "early end-of-line" if len(rows[row]) < width else "expected end-of-line"
                raise _Unreadable(f"element {element.name!r}: row {row}: {problem}")
            columns = zip(*rows) if rows else [()] * width
            for (name, code, _), words in zip(element.properties, columns):
                element.columns[name] = _number(element, name, code, words)
            continue
        values: dict[str, list[str]] = {name: [] for name, _, _ in element.properties}
        for row, fields in enumerate(rows):
            at = 0
            for name, _, length in element.properties:
                n = 1
                if length is not None and at < len(fields):
                    n = _count(fields[at])
                    at += 1
                    if n < 0:
                        raise _Unreadable(f"element {element.name!r}: row {row}: malformed length of list {name!r}")
                if at + n > len(fields):
                    raise _Unreadable(f"element {element.name!r}: row {row}: early end-of-line (property {name!r})")
                values[name] += fields[at : at + n]
                at += n
            if at != len(fields):
                raise _Unreadable(f"element {element.name!r}: row {row}: expected end-of-line")
        for name, code, length in element.properties:
            parsed = _number(element, name, code, values[name])
            if length is None:
                element.columns[name] = parsed


def _number(element: _Element, name: str, code: str, words: Sequence[str]) -> np.ndarray:
    """``words`` parsed as NumPy type ``code``; integers must be integers within the type's range."""
    where = f"element {element.name!r}: property {name!r}"
    try:
        if code[0] == "f":
            with np.errstate(over="ignore"):
                return np.array(words, dtype=code).reshape(len(words))
        ints = np.array(words, dtype=np.int64).reshape(len(words))
    except (ValueError, OverflowError):
        bad = next((w for w in words if not _parses(w, code)), words[0] if words else "")
        raise _Unreadable(f"{where}: malformed value {bad!r}") from None
    info = np.iinfo(code)
    out = (ints < info.min) | (ints > info.max)
    if out.any():
        raise _Unreadable(f"{where}: value {int(ints[out][0])} outside the range of {np.dtype(code).name}")
    return ints.astype(code)


def _count(word: str) -> int:
    """A count or list length written as a decimal integer; -1 if it is not one."""
    try:
        return max(int(word), -1)
    except ValueError:
        return -1


def _parses(word: str, code: str) -> bool:
    """Whether ``word`` is a number of the kind of ``code`` (an integer within int64 for an integer type)."""
    try:
        if code[0] == "f":
            float(word)
            return True
        return -(2**63) <= int(word) < 2**63
    except ValueError:
        return False
