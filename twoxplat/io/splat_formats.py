"""Gaussian splats in the web formats: Niantic ``.spz``, antimatter15 ``.splat``, PlayCanvas ``.compressed.ply``.

Each format has an encoder (:class:`Gaussians` -> bytes) and a decoder (file -> :class:`Gaussians`), in NumPy, written
from the formats' published layouts (no PyPI package for them is both well kept and pure CPU Python; gsplat's
exporter needs gsplat). :func:`write_gaussians` and :func:`read_gaussians` pick one by name (``ply``, ``spz``,
``splat``, ``compressed-ply``); the INRIA ``.ply`` itself is :mod:`twoxplat.io.ply`.

Conventions shared by the three formats:

* Coordinates are stored as they are, in the frame of the ``.ply`` (COLMAP/OpenCV axes, x right, y down,
  z forward), with no axis flip. That is how PlayCanvas ``splat-transform`` and SuperSplat read and write all
  three (SPZ's own library would flip y and z into its default RUB frame only when told the source frame).
* Quaternions are wxyz in :class:`Gaussians` and normalised before they are quantised (a zero one cannot be
  stored: that row is dropped with a warning); decoders return unit quaternions, sign arbitrary.
* Opacity is quantised as ``alpha = sigmoid(logit)`` in a byte; decoders clip alpha to half a step inside (0, 1),
  so a decoded logit is finite.
* ``f_dc`` colour is ``0.5 + SH_C0 * f_dc`` (or SPZ's own scale, below).
* Lost in every web format: view-dependent opacity (``opacity_sh_*``; the static opacity, the sphere average,
  is kept) and, except in compressed PLY (which keeps our header comments), :attr:`Gaussians.metadata`; SPZ keeps
  the one entry a renderer needs, the rasterize mode (``MODE_KEY``), as its antialiasing flag (the Mip-Splatting 2D
  filter, gsplat's antialiased mode). What is dropped for a scene is said in one warning line; values outside a format's range are clamped to it and counted
  in another. NaN/Inf never reach a file: a writer refuses them unless ``drop_nonfinite`` (the ``.ply`` rule),
  and decoders drop rows that decode to NaN/Inf, as :func:`~twoxplat.io.ply.read_ply` does.
"""

from __future__ import annotations

import gzip
import math
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from twoxplat.console import warn
from twoxplat.errors import bad_input
from twoxplat.gaussians import MODE_KEY, SH_C0, Gaussians
from twoxplat.io.atomic import atomic_path
from twoxplat.io.ply import (finite_rows, header_comments, read_header_comments, read_ply, read_ply_elements,
                             usable_gaussians, write_ply)

FORMATS = ("ply", "spz", "splat", "compressed-ply")
#: Output name endings -> format (``.compressed.ply`` before ``.ply``).
SUFFIXES = {".compressed.ply": "compressed-ply", ".spz": "spz", ".splat": "splat", ".ply": "ply"}
#: How messages name each format.
NAMES = {"ply": ".ply", "spz": "SPZ", "splat": ".splat", "compressed-ply": "compressed PLY"}
#: SH bands kept by each format (``.splat`` keeps only the DC colour).
MAX_SH_DEGREE = {"ply": 3, "spz": 3, "splat": 0, "compressed-ply": 3}


def format_of_name(path: str | os.PathLike) -> str | None:
    """The format a file name asks for, by its ending, or None."""
    name = Path(path).name.lower()
    return next((fmt for suffix, fmt in SUFFIXES.items() if name.endswith(suffix)), None)


def detect_format(path: Path) -> str:
    """The format of an existing file: by its first bytes (gzip or ``NGSP`` -> SPZ, ``ply`` -> compressed PLY when
    its header has a ``chunk`` element, else PLY), else by its name (``.splat`` has no magic number)."""
    if not path.is_file():
        raise bad_input(path, "file not found")
    with open(path, "rb") as f:
        head = f.read(65536)
    if head[:2] == b"\x1f\x8b" or head[:4] == b"NGSP":
        return "spz"
    if head[:3] == b"ply":
        return "compressed-ply" if b"\nelement chunk " in head.split(b"end_header")[0] else "ply"
    fmt = format_of_name(path)
    if fmt is None:
        raise bad_input(path, "not a Gaussian splat file (expected .ply, .compressed.ply, .spz or .splat)")
    return fmt


def read_gaussians(path: str | os.PathLike, fmt: str | None = None) -> Gaussians:
    """Read a Gaussian file of format ``fmt`` (detected when None) into float32 :class:`Gaussians`.

    Bad files (wrong magic, truncated, inconsistent) are a :class:`BadInputError` naming the file."""
    path = Path(path)
    fmt = fmt or detect_format(path)
    if fmt == "ply":
        return read_ply(path)
    if not path.is_file():
        raise bad_input(path, "file not found")
    decoded = _DECODERS[fmt](path)
    return usable_gaussians(path, decoded, allow_empty=False)


def write_gaussians(path: str | os.PathLike, gaussians: Gaussians, fmt: str, *, overwrite: bool = False,
                    drop_nonfinite: bool = False) -> Path:
    """Write ``gaussians`` as format ``fmt``, atomically and deterministically (same input, same bytes)."""
    path = Path(path)
    if fmt == "ply":
        return write_ply(path, gaussians, overwrite=overwrite, drop_nonfinite=drop_nonfinite)
    data = _ENCODERS[fmt](_Splats.of(path, gaussians, fmt, drop_nonfinite))
    with atomic_path(path, overwrite=overwrite) as tmp:
        tmp.write_bytes(data)
    return path


# ================================================================================ shared by the encoders
@dataclass
class _Splats:
    """The arrays an encoder quantises, float32 NumPy, N rows: ``means [N,3]``, ``quats [N,4]`` unit wxyz,
    ``log_scales [N,3]``, ``logits [N]``, ``sh [N,K,3]`` (K = (D+1)², D ≤ the format's degree)."""

    path: Path
    means: np.ndarray
    quats: np.ndarray
    log_scales: np.ndarray
    logits: np.ndarray
    sh: np.ndarray
    comments: list[str]
    clamped: dict[str, int]
    antialiased: bool  #: fitted in gsplat's antialiased mode (the Mip-Splatting 2D filter), metadata MODE_KEY

    @classmethod
    def of(cls, path: Path, g: Gaussians, fmt: str, drop_nonfinite: bool) -> "_Splats":
        """Checked and reduced to what ``fmt`` stores, with the warnings saying what is dropped."""
        comments = header_comments(g)  # before any work: metadata that cannot be written is an error
        degree = min(g.sh_degree, MAX_SH_DEGREE[fmt])
        _warn_lost(path, g, fmt, degree)

        def f32(t: torch.Tensor) -> np.ndarray:
            return t.detach().to(device="cpu", dtype=torch.float32).numpy()

        n = len(g)
        columns = [f32(g.means), f32(g.quats), f32(g.log_scales), f32(g.opacity_logits)[:, None],
                   f32(g.sh[:, : (degree + 1) ** 2]).reshape(n, -1)]  # fmt: skip
        rows = np.concatenate(columns, axis=1)
        rows = rows[finite_rows(path, rows, drop_nonfinite)]
        norm = np.linalg.norm(rows[:, 3:7], axis=1, keepdims=True)
        if (norm[:, 0] == 0).any():
            warn(f"{path}: dropped {int((norm == 0).sum())} of {len(rows)} Gaussians with an all-zero quaternion "
                 "(no rotation to store)")
            rows, norm = rows[norm[:, 0] > 0], norm[norm[:, 0] > 0]
        return cls(path, rows[:, :3], rows[:, 3:7] / norm, rows[:, 7:10], rows[:, 10],
                   rows[:, 11:].reshape(len(rows), -1, 3), comments, {}, g.metadata.get(MODE_KEY) == "antialiased")

    def clip(self, name: str, values: np.ndarray, lo: float, hi: float) -> np.ndarray:
        """``values`` clamped to ``[lo, hi]``, counting the clamped ones under ``name`` for :meth:`report`."""
        outside = int(((values < lo) | (values > hi)).sum())
        if outside:
            self.clamped[name] = self.clamped.get(name, 0) + outside
        return np.clip(values, lo, hi)

    def report(self, fmt: str) -> None:
        """One warning line with the clamped counts, if any."""
        if self.clamped:
            counts = ", ".join(f"{name} {count}" for name, count in self.clamped.items())
            warn(f"{self.path}: values outside the range {NAMES[fmt]} can store were clamped to it ({counts})")


def _warn_lost(path: Path, g: Gaussians, fmt: str, degree: int) -> None:
    lost = []
    if g.sh_degree > degree:
        lost.append(f"SH bands {degree + 1}-{g.sh_degree} (only SH degree {degree}, the base colour)")
    if g.opacity_sh is not None:
        lost.append("view-dependent opacity (opacity_sh_*; the average opacity is written)")
    if g.metadata and fmt != "compressed-ply":
        lost.append("the 2xplat metadata (producer, options)")
        if fmt == "splat" and g.metadata.get(MODE_KEY) == "antialiased":  # SPZ has a flag for it
            lost.append("the antialiased rasterize mode the splats were fitted in (render the .ply read back with "
                        "--rasterize-mode antialiased)")
    if lost:
        warn(f"{path}: {NAMES[fmt]} does not store {'; '.join(lost)}: dropped")


def _alpha_bytes(s: _Splats) -> np.ndarray:
    """``[N]`` uint8 ``round(255 sigmoid(logit))``."""
    with np.errstate(over="ignore"):
        return np.round(255 / (1 + np.exp(-s.logits.astype(np.float64)))).astype(np.uint8)


def _logits_from_bytes(alpha: np.ndarray) -> np.ndarray:
    """Logits of byte alphas, alpha clipped half a step inside (0, 1) so that 0 and 255 stay finite."""
    a = np.clip(alpha.astype(np.float64) / 255, 0.5 / 255, 1 - 0.5 / 255)
    return np.log(a / (1 - a)).astype(np.float32)


def _largest_first(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smallest-three split of unit quaternions ``[N,4]``: ``(index of the largest |component| [N], the other
    three [N,3] in component order)``, the sign chosen so that the dropped component is positive."""
    index = np.abs(q).argmax(axis=1)
    q = q * np.where(q[np.arange(len(q)), index] < 0, -1, 1)[:, None]
    others = np.ones(q.shape, dtype=bool)
    others[np.arange(len(q)), index] = False
    return index, q[others].reshape(len(q), 3)


def _with_largest(index: np.ndarray, others: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_largest_first`: the unit quaternions ``[N,4]`` (the largest one is ``√(1 − Σ others²)``)."""
    n = len(index)
    q = np.zeros((n, 4), dtype=np.float32)
    largest = np.sqrt(np.maximum(0, 1 - (others.astype(np.float64) ** 2).sum(axis=1)))
    q[np.arange(n), index] = largest
    keep = np.ones((n, 4), dtype=bool)
    keep[np.arange(n), index] = False
    q[keep] = others.reshape(-1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _gaussians(means, quats, log_scales, logits, sh, metadata=None) -> Gaussians:
    """float32 :class:`Gaussians` from decoded NumPy arrays (shapes as in :class:`_Splats`)."""
    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.array(a, dtype=np.float32))  # a copy: decoded arrays may be read-only views

    return Gaussians(means=t(means), quats=t(quats), log_scales=t(log_scales), opacity_logits=t(logits), sh=t(sh),
                     metadata=metadata or {})


# ================================================================================ SPZ (Niantic)
#: Header: magic "NGSP" (0x5053474e), version, point count (uint32 each), SH degree, fractional bits, flags,
#: reserved (uint8 each), little-endian; then, all gzip-compressed: positions, alphas, colours, scales, rotations, SH.
_SPZ_HEADER = struct.Struct("<IIIBBBB")
_SPZ_MAGIC = 0x5053474E
_SPZ_VERSION = 3
_SPZ_COLOR_SCALE = 0.15  # f_dc is stored as 0.5 + 0.15 f_dc in a byte, not with SH_C0
_SPZ_FRACTIONAL_BITS = 12  # positions in 1/4096 units, up to ±2048 (fewer bits for larger scenes)
_SH_BITS = {1: 5, 2: 4, 3: 4}  # kept bits of the SH byte per band (the library's defaults)


def encode_spz(s: _Splats) -> bytes:
    """SPZ version 3: one gzip stream (mtime 0, so the bytes are deterministic) of the header and, per splat:

    * positions: 3 × 24-bit signed fixed point, ``round(x · 2^f)`` with ``f`` = 12 fractional bits, fewer (down to 4)
      when the scene reaches beyond ±2048; resolution ``2^-f``.
    * alpha: 1 byte, ``round(255 sigmoid(logit))``.
    * colour: 3 bytes, ``round(255 (0.5 + 0.15 f_dc))``: ``f_dc`` in about ±3.33, step 1/38.25.
    * scales: 3 bytes, ``round(16 (log σ + 10))``: ``log σ`` in [−10, 5.94], step 1/16.
    * rotation: 4 bytes, smallest three of the xyzw quaternion: 2 bits the index of the largest component, then per
      other component (in order, first in the high bits) a sign bit and 9 bits of ``|v| √2``.
    * SH (bands 1-3): one byte per coefficient, coefficient-major with RGB inner, ``round(128 v) + 128`` rounded to
      5 kept bits for band 1 and 4 for bands 2-3 (v in [−1, 1), steps 1/16 and 1/8).
    """
    n, degree = len(s.means), round(s.sh.shape[1] ** 0.5) - 1
    limit = float(np.abs(s.means).max(initial=0))
    bits = _SPZ_FRACTIONAL_BITS
    while bits > 4 and limit * 2**bits > 2**23 - 1:
        bits -= 1
    fixed = np.round(s.clip("positions", s.means.astype(np.float64) * 2**bits, -(2**23 - 1), 2**23 - 1))
    positions = fixed.astype("<i4").view(np.uint8).reshape(n, 3, 4)[:, :, :3]
    colors = s.clip("colours", np.round(255 * (0.5 + _SPZ_COLOR_SCALE * s.sh[:, 0].astype(np.float64))), 0, 255)
    scales = s.clip("scales", np.round(16 * (s.log_scales.astype(np.float64) + 10)), 0, 255)
    index, others = _largest_first(s.quats[:, [1, 2, 3, 0]])
    rotations = index.astype(np.uint32) << 30
    for k in range(3):
        magnitude = np.minimum(np.round(np.abs(others[:, k]) * math.sqrt(2) * 511), 511).astype(np.uint32)
        rotations |= (((others[:, k] < 0).astype(np.uint32) << 9) | magnitude) << (10 * (2 - k))
    header = _SPZ_HEADER.pack(_SPZ_MAGIC, _SPZ_VERSION, n, degree, bits, int(s.antialiased), 0)
    body = [positions, _alpha_bytes(s), colors.astype(np.uint8), scales.astype(np.uint8),
            rotations.astype("<u4"), _spz_sh_bytes(s)]  # fmt: skip
    s.report("spz")
    return gzip.compress(header + b"".join(np.ascontiguousarray(a).tobytes() for a in body), mtime=0)


def _spz_sh_bytes(s: _Splats) -> np.ndarray:
    """``[N, K−1, 3]`` uint8 SH bytes (band-dependent kept bits, see :func:`encode_spz`)."""
    rest = s.sh[:, 1:].astype(np.float64)
    band = np.floor(np.sqrt(np.arange(1, s.sh.shape[1]))).astype(int)  # band of each coefficient
    step = np.array([2 ** (8 - _SH_BITS[b]) for b in band])[None, :, None]
    q = np.round(rest * 128) + 128
    q = (q + step // 2) // step * step
    return s.clip("SH", q, 0, 255).astype(np.uint8)


def decode_spz(path: Path) -> Gaussians:
    """Read SPZ versions 1-3 (gzip). Version 4 (zstd streams, no zstd in the standard library) is refused."""
    raw = path.read_bytes()
    if raw[:4] == b"NGSP":
        raise bad_input(path, "SPZ version 4 (zstd) is not supported; re-save it as version 3, e.g. "
                              "splat-transform --spz-version 3 IN.spz OUT.spz")
    try:
        data = gzip.decompress(raw)
    except (OSError, EOFError, zlib.error) as exc:
        raise bad_input(path, f"not a readable SPZ file (gzip: {exc})") from None
    if len(data) < _SPZ_HEADER.size:
        raise bad_input(path, f"truncated SPZ file ({len(data)}-byte stream, shorter than the header)")
    magic, version, n, degree, bits, flags, _ = _SPZ_HEADER.unpack_from(data)
    if magic != _SPZ_MAGIC:
        raise bad_input(path, f"not an SPZ file (magic {magic:#010x}, expected {_SPZ_MAGIC:#010x})")
    if version not in (1, 2, 3) or degree > 3:
        raise bad_input(path, f"SPZ version {version}, SH degree {degree}: only versions 1-3, degrees 0-3 are read")
    k = (degree + 1) ** 2
    sizes = {"positions": 6 if version == 1 else 9, "alphas": 1, "colors": 3, "scales": 3,
             "rotations": 4 if version == 3 else 3, "sh": 3 * (k - 1)}  # fmt: skip
    expected = _SPZ_HEADER.size + n * sum(sizes.values())
    if len(data) < expected:
        raise bad_input(path, f"truncated SPZ file: {n} splats need {expected} bytes, the stream has {len(data)}")
    streams, offset = {}, _SPZ_HEADER.size
    for name, size in sizes.items():
        streams[name] = np.frombuffer(data, np.uint8, n * size, offset).reshape(n, size)
        offset += n * size
    if version == 1:
        means = streams["positions"].copy().view("<f2").astype(np.float32)
    else:
        b = streams["positions"].reshape(n, 3, 3).astype(np.int32)
        fixed = b[..., 0] | (b[..., 1] << 8) | (b[..., 2] << 16)
        means = (np.where(fixed & 0x800000, fixed - (1 << 24), fixed) / 2.0**bits).astype(np.float32)
    sh = np.concatenate([(streams["colors"][:, None] / 255 - 0.5) / _SPZ_COLOR_SCALE,
                         (streams["sh"].reshape(n, k - 1, 3).astype(np.float32) - 128) / 128], axis=1)
    return _gaussians(means, _spz_quats(streams["rotations"], version), streams["scales"] / 16 - 10,
                      _logits_from_bytes(streams["alphas"][:, 0]), sh,
                      {MODE_KEY: "antialiased"} if flags & 1 else {})  # flag 1: the Mip-Splatting filter


def _spz_quats(rotations: np.ndarray, version: int) -> np.ndarray:
    """wxyz unit quaternions ``[N,4]`` from SPZ rotation bytes ``[N,3]`` (v1-2: xyz) or ``[N,4]`` (v3)."""
    if version < 3:
        xyz = rotations / 127.5 - 1
        w = np.sqrt(np.maximum(0, 1 - (xyz**2).sum(axis=1, keepdims=True)))
        q = np.concatenate([w, xyz], axis=1)
        return (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)
    packed = rotations.copy().view("<u4")[:, 0]
    fields = np.stack([(packed >> (10 * (2 - k))) & 1023 for k in range(3)], axis=1)
    others = np.where(fields & 512, -1.0, 1.0) * (fields & 511) / 511 / math.sqrt(2)
    return _with_largest((packed >> 30).astype(int), others)[:, [3, 0, 1, 2]]


# ================================================================================ .splat (antimatter15)
#: 32 bytes per splat, no header: position 3 × float32, linear scale 3 × float32, RGBA 4 × uint8, rotation 4 × uint8.
_SPLAT_RECORD = np.dtype([("position", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rotation", "u1", 4)])


def encode_splat(s: _Splats) -> bytes:
    """antimatter15 ``.splat``: no SH beyond the DC colour, in file order (no sorting).

    * position: float32 as is; scale: ``exp(log σ)`` as float32 (``log σ`` clamped to [−87, 88], float32's range).
    * RGBA: ``round(255 (0.5 + SH_C0 f_dc))`` (colour clamped to [0, 1]: brighter-than-white DC is lost) and
      ``round(255 sigmoid(logit))``.
    * rotation: wxyz, ``round(128 q + 128)`` clamped to [0, 255] (step 1/128; decoders renormalise).
    """
    records = np.zeros(len(s.means), _SPLAT_RECORD)
    records["position"] = s.means
    records["scale"] = np.exp(s.clip("scales", s.log_scales, -87, 88))
    colors = s.clip("colours", np.round(255 * (0.5 + SH_C0 * s.sh[:, 0].astype(np.float64))), 0, 255)
    records["rgba"] = np.concatenate([colors, _alpha_bytes(s)[:, None]], axis=1)
    records["rotation"] = np.clip(np.round(128 * s.quats.astype(np.float64) + 128), 0, 255)
    s.report("splat")
    return records.tobytes()


def decode_splat(path: Path) -> Gaussians:
    raw = path.read_bytes()
    if len(raw) % _SPLAT_RECORD.itemsize:
        raise bad_input(path, f"not a .splat file: {len(raw)} bytes is not a whole number of 32-byte splats")
    records = np.frombuffer(raw, _SPLAT_RECORD)
    q = (records["rotation"].astype(np.float32) - 128) / 128
    with np.errstate(divide="ignore", invalid="ignore"):  # zero scales / quaternions: dropped by the caller
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        log_scales = np.log(records["scale"])
    dc = (records["rgba"][:, :3] / 255 - 0.5) / SH_C0
    return _gaussians(records["position"], q, log_scales, _logits_from_bytes(records["rgba"][:, 3]), dc[:, None])


# ================================================================================ compressed PLY (PlayCanvas)
_CHUNK = 256  # splats per chunk
_CHUNK_PROPERTIES = ["min_x", "min_y", "min_z", "max_x", "max_y", "max_z",
                     "min_scale_x", "min_scale_y", "min_scale_z", "max_scale_x", "max_scale_y", "max_scale_z",
                     "min_r", "min_g", "min_b", "max_r", "max_g", "max_b"]  # fmt: skip
_PACKED = ["packed_position", "packed_rotation", "packed_scale", "packed_color"]


def morton_order(means: np.ndarray) -> np.ndarray:
    """``[N]`` indices sorting ``means [N,3]`` along a Z-order curve (10 bits per axis over the bounding box)."""
    lo, hi = means.min(axis=0, initial=np.inf), means.max(axis=0, initial=-np.inf)
    cells = ((means - lo) / np.where(hi > lo, hi - lo, 1) * 1023).astype(np.int64)
    code = np.zeros(len(means), dtype=np.int64)
    for bit in range(10):
        for axis in range(3):
            code |= ((cells[:, axis] >> bit) & 1) << (3 * bit + axis)
    return np.argsort(code, kind="stable")


def _pack_bits(t: np.ndarray, bits: tuple[int, ...]) -> np.ndarray:
    """Fractions ``t [N,c]`` in [0, 1] rounded to ``bits[c]``-bit integers, packed into uint32 ``[N]``, the first
    column in the highest bits."""
    packed, shift = np.zeros(len(t), dtype=np.uint32), sum(bits)
    for c, b in enumerate(bits):
        shift -= b
        m = (1 << b) - 1
        packed |= np.clip(np.round(t[:, c] * m), 0, m).astype(np.uint32) << shift
    return packed


def _unpack_bits(packed: np.ndarray, bits: tuple[int, ...]) -> np.ndarray:
    """Inverse of :func:`_pack_bits`: fractions ``[N, len(bits)]``."""
    out, shift = [], sum(bits)
    for b in bits:
        shift -= b
        out.append(((packed >> shift) & ((1 << b) - 1)) / ((1 << b) - 1))
    return np.stack(out, axis=1)


def _chunk_bounds(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-chunk ``(min, max)`` ``[C,3]`` of ``values [N,3]``."""
    starts = np.arange(0, len(values), _CHUNK)
    return np.minimum.reduceat(values, starts, axis=0), np.maximum.reduceat(values, starts, axis=0)


def _per_splat(lo: np.ndarray, hi: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Chunk bounds ``[C,3]`` repeated for each of the ``n`` splats."""
    return np.repeat(lo, _CHUNK, axis=0)[:n].astype(np.float64), np.repeat(hi, _CHUNK, axis=0)[:n].astype(np.float64)


def _pack_in_bounds(values: np.ndarray, lo: np.ndarray, hi: np.ndarray, bits: tuple[int, ...]) -> np.ndarray:
    """``values [N,3]`` as fractions of their chunk's range ``[lo, hi]`` (0 where the range is empty), packed."""
    lo, hi = _per_splat(lo, hi, len(values))
    return _pack_bits(np.where(hi > lo, (values - lo) / np.where(hi > lo, hi - lo, 1), 0), bits)


def _unpack_in_bounds(packed: np.ndarray, lo: np.ndarray, hi: np.ndarray, bits: tuple[int, ...]) -> np.ndarray:
    """Inverse of :func:`_pack_in_bounds`: ``[N,3]`` float32."""
    lo, hi = _per_splat(lo, hi, len(packed))
    return (lo + _unpack_bits(packed, bits) * (hi - lo)).astype(np.float32)


def encode_compressed_ply(s: _Splats) -> bytes:
    """PlayCanvas compressed PLY: a binary PLY of three elements, splats in Morton order (:func:`morton_order`, as
    SuperSplat writes them: each chunk of 256 consecutive splats is then small, which is what the quantisation is
    relative to). Our ``2xplat`` header comments are kept (viewers ignore comments).

    * ``chunk`` (one per 256 splats): 18 floats, the chunk's min and max of x y z, of log σ, and of the colour
      ``0.5 + SH_C0 f_dc`` per channel.
    * ``vertex``: 4 uint32. ``packed_position`` and ``packed_scale``: 11, 10, 11 bits (x y z, x in the high bits) of
      the fraction of the chunk's range. ``packed_rotation``: 2 bits the index of the largest wxyz component, then
      the other three as 10-bit ``v/√2 + 0.5``. ``packed_color``: 8 bits each of the colour's fraction of the chunk
      range, and ``sigmoid(logit)``.
    * ``sh`` (SH degree ≥ 1): uchar ``f_rest_*`` in the ``.ply``'s channel-major order,
      ``floor(256 (v/8 + 0.5))`` clamped to [0, 255] (v in [−4, 4], step 1/32).
    """
    order = morton_order(s.means)
    means, log_scales, quats = s.means[order], s.log_scales[order], s.quats[order]
    colors, rest = 0.5 + SH_C0 * s.sh[order, 0], s.sh[order, 1:]
    n, k = len(means), s.sh.shape[1]
    bounds = [_chunk_bounds(means), _chunk_bounds(log_scales), _chunk_bounds(colors)]
    chunks = np.concatenate([np.concatenate(pair, axis=1) for pair in bounds], axis=1).astype("<f4")
    index, others = _largest_first(quats)
    vertex = np.stack([
        _pack_in_bounds(means, *bounds[0], (11, 10, 11)),
        _pack_bits(others / math.sqrt(2) + 0.5, (10, 10, 10)) | (index.astype(np.uint32) << 30),
        _pack_in_bounds(log_scales, *bounds[1], (11, 10, 11)),
        (_pack_in_bounds(colors, *bounds[2], (8, 8, 8)) << 8) | _alpha_bytes(s)[order].astype(np.uint32),
    ], axis=1).astype("<u4")  # fmt: skip
    sh = rest.transpose(0, 2, 1).reshape(n, 3 * (k - 1)).astype(np.float64)  # channel-major, as f_rest_*
    sh_bytes = s.clip("SH", np.floor(256 * (sh / 8 + 0.5)), 0, 255).astype(np.uint8)
    lines = ["ply", "format binary_little_endian 1.0", *(f"comment {c}" for c in s.comments),
             f"element chunk {len(chunks)}", *(f"property float {p}" for p in _CHUNK_PROPERTIES),
             f"element vertex {n}", *(f"property uint {p}" for p in _PACKED)]  # fmt: skip
    if k > 1:
        lines += [f"element sh {n}", *(f"property uchar f_rest_{i}" for i in range(3 * (k - 1)))]
    s.report("compressed-ply")
    return "\n".join([*lines, "end_header"]).encode("ascii") + b"\n" + chunks.tobytes() + vertex.tobytes() + \
        sh_bytes.tobytes()


def decode_compressed_ply(path: Path) -> Gaussians:
    """Read a compressed PLY (splat-transform's, SuperSplat's, ours): chunk colour bounds are optional (older files
    store the colour fraction directly); SH bytes decode as ``8 ((b + 0.5)/256 − 0.5)``, 0 and 255 as ∓4."""
    ply = read_ply_elements(path)
    chunk, vertex, sh_el = (ply.elements.get(name) for name in ("chunk", "vertex", "sh"))
    if chunk is None or vertex is None:
        raise bad_input(path, "not a compressed splat PLY (needs 'chunk' and 'vertex' elements)")
    missing = [p for p in _CHUNK_PROPERTIES[:12] + _PACKED if p not in {**chunk.columns, **vertex.columns}]
    if missing:
        raise bad_input(path, f"compressed splat PLY without {' '.join(missing)}")
    n = vertex.count
    if chunk.count != -(-n // _CHUNK):
        raise bad_input(path, f"{chunk.count} chunks for {n} splats; expected {-(-n // _CHUNK)} (256 splats each)")

    def bounds(names: list[str]) -> tuple[np.ndarray, np.ndarray]:
        values = np.stack([chunk.columns[p].astype(np.float32) for p in names], axis=1)
        return values[:, :3], values[:, 3:]

    words = {p: vertex.columns[p].astype(np.uint32) for p in _PACKED}
    means = _unpack_in_bounds(words["packed_position"], *bounds(_CHUNK_PROPERTIES[:6]), (11, 10, 11))
    log_scales = _unpack_in_bounds(words["packed_scale"], *bounds(_CHUNK_PROPERTIES[6:12]), (11, 10, 11))
    unit = np.zeros((chunk.count, 3)), np.ones((chunk.count, 3))
    color_bounds = bounds(_CHUNK_PROPERTIES[12:]) if "min_r" in chunk.columns else unit
    colors = _unpack_in_bounds(words["packed_color"] >> 8, *color_bounds, (8, 8, 8))
    others = (_unpack_bits(words["packed_rotation"], (10, 10, 10)) - 0.5) * math.sqrt(2)
    quats = _with_largest((words["packed_rotation"] >> 30).astype(int), others)
    sh = ((colors - 0.5) / SH_C0)[:, None]
    if sh_el is not None:
        sh = np.concatenate([sh, _compressed_sh(path, sh_el, n)], axis=1)
    return _gaussians(means, quats, log_scales, _logits_from_bytes(words["packed_color"] & 255), sh,
                      read_header_comments(path, ply.comments).get("metadata"))


def _compressed_sh(path: Path, element, n: int) -> np.ndarray:
    """``[N, K−1, 3]`` SH bands ≥ 1 from the ``sh`` element's uchar ``f_rest_*`` (channel-major)."""
    names = [f"f_rest_{i}" for i in range(len(element.columns))]
    if element.count != n or len(names) not in (9, 24, 45) or any(name not in element.columns for name in names):
        raise bad_input(path, f"'sh' element of {element.count} rows × {len(names)} properties; expected {n} rows of "
                              "f_rest_0.. (9, 24 or 45)")
    b = np.stack([element.columns[name].astype(np.float32) for name in names], axis=1)
    v = np.where(b == 0, -4, np.where(b == 255, 4, 8 * ((b + 0.5) / 256 - 0.5)))
    return v.reshape(n, 3, -1).transpose(0, 2, 1)


_ENCODERS = {"spz": encode_spz, "splat": encode_splat, "compressed-ply": encode_compressed_ply}
_DECODERS = {"spz": decode_spz, "splat": decode_splat, "compressed-ply": decode_compressed_ply}
