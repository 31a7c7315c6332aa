"""PRoPE camera attention and the 2-D RoPE frame attention of the MVP appearance expert.

PRoPE (projective positional encoding) makes attention between the tokens of several cameras depend on the
relative projective transform ``P_i · P_j⁻¹`` of their cameras, plus a 2-D RoPE on the patch grid. MVP uses it in
its group-wise (stage 2) and global (stage 3) blocks; its frame-wise blocks of stages 2-3 use the RoPE part only.

Token layout everywhere: ``[batch, heads, cameras * L, head_dim]`` with ``L = registers + py·px`` tokens per camera,
each camera's registers first, then its patches row-major (column fastest). Conventions (README §4 "PRoPE"):

* ``P = lift(K̃) · w2c`` with ``K̃`` the intrinsics normalised by the full image (image plane in ``[-½, ½]²``) and
  ``lift`` the 4×4 block-diagonal embedding; without ``K`` it is the GTA variant ``P = w2c``.
* ``head_dim D`` splits into ``[projective D/2 | RoPE-x D/4 | RoPE-y D/4]``. On the projective block every 4-vector
  chunk of q gets ``Pᵀ``, of k and v ``P⁻¹``, and of the output ``P``. On the RoPE blocks q, k *and* v are rotated
  forward by the patch column / row and the output is rotated back.
* RoPE: base 100, angle ``pos · 100^(-k/F)`` for ``k < F`` frequencies, split-half pairing (feature ``i`` with
  ``i + F``), forward rotation ``(a, b) -> (a cos + b sin, -a sin + b cos)``. Registers sit at ``(0, 0)`` and
  patches at ``(col + 1, row + 1)``; without registers patches sit at ``(col, row)`` (README quirk 4).
* RoPE-only path: ``[RoPE-x D/2 | RoPE-y D/2]`` on q and k only.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from twoxplat.cameras import intrinsics_matrix, invert_se3, normalize_intrinsics_prope

ROPE_BASE = 100.0


# ------------------------------------------------------------------------------------------------- attention
def attend(q: Tensor, k: Tensor, v: Tensor) -> Tensor:
    """Scaled dot-product attention ``[..., L, D] -> [..., L, D]`` with the default ``1/√D`` scale.

    On CUDA, FlashAttention (then memory-efficient attention) is preferred, which torch picks for fp16/bf16
    inputs; on CPU this is torch's fused SDPA.
    """
    if q.is_cuda:
        from torch.nn.attention import SDPBackend, sdpa_kernel

        backends = [SDPBackend.FLASH_ATTENTION, SDPBackend.EFFICIENT_ATTENTION, SDPBackend.MATH]
        with sdpa_kernel(backends, set_priority=True):
            return F.scaled_dot_product_attention(q, k, v)
    return F.scaled_dot_product_attention(q, k, v)


# ------------------------------------------------------------------------------------------------------ RoPE
def rope_positions(patches_x: int, patches_y: int, num_registers: int) -> tuple[Tensor, Tensor]:
    """Integer token positions ``(x [L], y [L])`` of one camera, ``L = num_registers + py·px``."""
    offset = 1 if num_registers > 0 else 0
    cpu = torch.device("cpu")
    rows, cols = torch.meshgrid(
        torch.arange(patches_y, device=cpu), torch.arange(patches_x, device=cpu), indexing="ij"
    )
    regs = torch.zeros(num_registers, dtype=torch.long, device=cpu)
    return torch.cat([regs, cols.flatten() + offset]), torch.cat([regs, rows.flatten() + offset])


def rope_tables(
    patches_x: int, patches_y: int, num_registers: int, num_freqs: int, device: torch.device | None = None
) -> dict[str, Tensor]:
    """cos/sin tables ``[1, 1, L, num_freqs]`` (float32) for the column (``x``) and row (``y``) positions.

    Returns ``{"x_0": cos_x, "x_1": sin_x, "y_0": cos_y, "y_1": sin_y}`` (the official buffer suffixes).
    The tables are computed on the CPU and then moved to ``device`` (so building on the meta device is cheap).
    """
    freqs = ROPE_BASE ** (-torch.arange(num_freqs, dtype=torch.float32, device="cpu") / num_freqs)
    pos_x, pos_y = rope_positions(patches_x, patches_y, num_registers)
    tables = {}
    for axis, pos in (("x", pos_x), ("y", pos_y)):
        angles = pos.float()[:, None] * freqs[None, :]
        tables[f"{axis}_0"] = torch.cos(angles)[None, None].to(device)
        tables[f"{axis}_1"] = torch.sin(angles)[None, None].to(device)
    return tables


def rope_rotate(x: Tensor, cos: Tensor, sin: Tensor, inverse: bool = False) -> Tensor:
    """Rotate split-half pairs of ``x`` ``[..., L, 2F]`` by angles with ``cos``/``sin`` ``[..., L, F]``.

    Forward: ``(a, b) -> (a cos + b sin, -a sin + b cos)``; ``inverse=True`` undoes it.
    """
    a, b = x.chunk(2, dim=-1)
    if inverse:
        sin = -sin
    return torch.cat([a * cos + b * sin, b * cos - a * sin], dim=-1)


def _per_camera(x: Tensor, cameras: int) -> Tensor:
    """``[B, H, C·L, D] -> [B, H, C, L, D]``."""
    b, h, n, d = x.shape
    if n % cameras:
        raise ValueError(f"{n} tokens do not split into {cameras} cameras")
    return x.reshape(b, h, cameras, n // cameras, d)


def _rotate_xy(x: Tensor, tables: dict[str, Tensor], inverse: bool = False) -> Tensor:
    """RoPE on ``x`` ``[B, H, C, L, 2·2F]``: the first half by the column tables, the second by the row tables."""
    tx, ty = x.chunk(2, dim=-1)
    tx = rope_rotate(tx, tables["x_0"][:, :, None], tables["x_1"][:, :, None], inverse)
    ty = rope_rotate(ty, tables["y_0"][:, :, None], tables["y_1"][:, :, None], inverse)
    return torch.cat([tx, ty], dim=-1)


def rope_qk(q: Tensor, k: Tensor, tables: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
    """RoPE-only transform of q and k ``[B, H, C·L, D]``: column on ``[0, D/2)``, row on ``[D/2, D)``.

    ``tables`` are the ``D/4``-frequency tables of :func:`rope_tables`, tiled over the ``C`` cameras.
    """
    length = tables["x_0"].shape[-2]
    if q.shape[-2] % length:
        raise ValueError(f"{q.shape[-2]} tokens are not a whole number of {length}-token frames")
    cameras = q.shape[-2] // length
    return tuple(_rotate_xy(_per_camera(t, cameras), tables).flatten(2, 3) for t in (q, k))


def rope_attention(q: Tensor, k: Tensor, v: Tensor, tables: dict[str, Tensor]) -> Tensor:
    """Frame-wise attention with 2-D RoPE on q and k (v and the output untouched). Shapes ``[B, H, C·L, D]``."""
    q, k = rope_qk(q, k, tables)
    return attend(q, k, v)


# ----------------------------------------------------------------------------------------------------- PRoPE
def prope_projections(
    viewmats: Tensor, Ks: Tensor | None, image_width: int, image_height: int
) -> tuple[Tensor, Tensor]:
    """Camera projections ``P`` and ``P⁻¹`` ``[B, C, 4, 4]``.

    Args:
        viewmats: ``[B, C, 4, 4]`` world-to-camera, OpenCV axes.
        Ks: ``[B, C, 3, 3]`` intrinsics in pixels of the ``image_width × image_height`` image, or None (GTA).
    """
    with torch.autocast(viewmats.device.type, enabled=False):  # camera matrices stay in full precision
        P, P_inv = viewmats, invert_se3(viewmats)
        if Ks is not None:
            Kn = normalize_intrinsics_prope(Ks, image_width, image_height)
            lift = torch.eye(4, dtype=Kn.dtype, device=Kn.device).expand(Kn.shape[:-2] + (4, 4)).clone()
            lift[..., :3, :3] = Kn
            lift_inv = lift.clone()
            lift_inv[..., :3, :3] = _inverse_normalized_intrinsics(Kn)
            P = lift @ viewmats
            P_inv = P_inv @ lift_inv
    return P, P_inv


def _inverse_normalized_intrinsics(Kn: Tensor) -> Tensor:
    """Closed-form inverse of upper-triangular pinhole intrinsics ``[..., 3, 3]`` (no skew)."""
    fx, fy, cx, cy = Kn[..., 0, 0], Kn[..., 1, 1], Kn[..., 0, 2], Kn[..., 1, 2]
    return intrinsics_matrix(torch.stack([1 / fx, 1 / fy, -cx / fx, -cy / fy], dim=-1))


def _apply_projective(x: Tensor, M: Tensor) -> Tensor:
    """Apply ``M [B, C, 4, 4]`` to every 4-vector chunk of ``x [B, H, C, L, 4m]``."""
    chunks = x.unflatten(-1, (-1, 4))
    return torch.einsum("bcij,bhclmj->bhclmi", M, chunks).flatten(-2)


def prope_qkv(q: Tensor, k: Tensor, v: Tensor, viewmats: Tensor, Ks: Tensor | None, tables: dict[str, Tensor],
              image_width: int, image_height: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The PRoPE transforms applied before SDPA.

    Args:
        q, k, v: ``[B, H, C·L, D]``.
        viewmats, Ks: see :func:`prope_projections` (``C`` cameras).
        tables: the ``D/8``-frequency tables of :func:`rope_tables`.
    Returns:
        ``(q', k', v', P)``: the transformed ``[B, H, C·L, D]`` tensors and ``P`` ``[B, C, 4, 4]`` for the output.
    """
    cameras = viewmats.shape[-3]
    P, P_inv = prope_projections(viewmats, Ks, image_width, image_height)

    def transform(t: Tensor, M: Tensor) -> Tensor:
        proj, rope = _per_camera(t, cameras).chunk(2, dim=-1)
        return torch.cat([_apply_projective(proj, M.to(t.dtype)), _rotate_xy(rope, tables)], dim=-1).flatten(2, 3)

    return transform(q, P.transpose(-1, -2)), transform(k, P_inv), transform(v, P_inv), P


def prope_output(o: Tensor, P: Tensor, tables: dict[str, Tensor]) -> Tensor:
    """The PRoPE output transform: ``P`` on the projective block, inverse rotations on the RoPE blocks."""
    proj, rope = _per_camera(o, P.shape[-3]).chunk(2, dim=-1)
    proj = _apply_projective(proj, P.to(o.dtype))
    return torch.cat([proj, _rotate_xy(rope, tables, inverse=True)], dim=-1).flatten(2, 3)


def prope_attention(q: Tensor, k: Tensor, v: Tensor, viewmats: Tensor, Ks: Tensor | None, tables: dict[str, Tensor],
                    image_width: int, image_height: int) -> Tensor:
    """PRoPE attention over the tokens of ``C`` cameras: ``[B, H, C·L, D] -> [B, H, C·L, D]``."""
    q, k, v, P = prope_qkv(q, k, v, viewmats, Ks, tables, image_width, image_height)
    return prope_output(attend(q, k, v), P, tables)


class PropeAttention(nn.Module):
    """Holds the cos/sin tables of one resolution for PRoPE and RoPE-only attention (official ``attention2/3``).

    The tables are non-persistent buffers (``coeffs_{x,y}_{0,1}`` with ``D/8`` frequencies for PRoPE,
    ``coeffs_{x,y}_single_{0,1}`` with ``D/4`` for the RoPE-only path), shape ``[1, 1, L, F]`` for one camera.
    They are not in any checkpoint; :meth:`set_resolution` rebuilds them for another image size (README quirk 3).
    """

    def __init__(
        self, head_dim: int, patches_x: int, patches_y: int, image_width: int, image_height: int, num_registers: int
    ) -> None:
        super().__init__()
        if head_dim % 8:
            raise ValueError(f"PRoPE needs head_dim divisible by 8, got {head_dim}")
        self.head_dim = head_dim
        self.num_registers = num_registers
        self.set_resolution(patches_x, patches_y, image_width, image_height)

    def set_resolution(self, patches_x: int, patches_y: int, image_width: int, image_height: int) -> None:
        """Rebuild the tables for a ``patches_x × patches_y`` grid of an ``image_width × image_height`` image."""
        device = getattr(self, "coeffs_x_0", torch.empty(0)).device
        self.patches_x, self.patches_y = patches_x, patches_y
        self.image_width, self.image_height = image_width, image_height
        for suffix, freqs in (("", self.head_dim // 8), ("_single", self.head_dim // 4)):
            tables = rope_tables(patches_x, patches_y, self.num_registers, freqs, device=device)
            for key, table in tables.items():
                axis, kind = key.split("_")
                self.register_buffer(f"coeffs_{axis}{suffix}_{kind}", table, persistent=False)

    def tables(self, single: bool) -> dict[str, Tensor]:
        suffix = "_single" if single else ""
        return {f"{a}_{i}": getattr(self, f"coeffs_{a}{suffix}_{i}") for a in "xy" for i in "01"}

    def forward(
        self, q: Tensor, k: Tensor, v: Tensor, viewmats: Tensor | None = None, Ks: Tensor | None = None
    ) -> Tensor:
        """PRoPE attention when ``viewmats`` ``[B, C, 4, 4]`` (w2c) is given, RoPE-only frame attention otherwise.

        q, k, v: ``[B, H, C·L, D]``; Ks: ``[B, C, 3, 3]`` pixel intrinsics or None (GTA).
        """
        if viewmats is None:
            return rope_attention(q, k, v, self.tables(single=True))
        return prope_attention(
            q, k, v, viewmats, Ks, self.tables(single=False), self.image_width, self.image_height
        )

    def extra_repr(self) -> str:
        return (
            f"head_dim={self.head_dim}, patches=({self.patches_x}, {self.patches_y}), "
            f"image=({self.image_width}, {self.image_height}), registers={self.num_registers}"
        )
