"""Depth Anything 3 (any-view) geometry expert: our implementation of the upstream network.

Layers follow REFERENCE.md §3.1 and conformance/README.md §4/§7 (quirks 8, 9, 15, 20-24). Module names give
``state_dict`` keys equal to the upstream ones, so the published files load with prefix selection only:

* :class:`DA3Net` (upstream ``DepthAnything3Net``): ``backbone.pretrained.*`` (DINOv2-style ViT with the DA3
  changes), ``head.*`` (DualDPT depth + ray head), ``cam_dec.*`` (camera decoder), ``cam_enc.*`` (camera encoder).
  The giant GS head (``gs_head.*``) is not implemented; loaders ignore its keys.
* :class:`DepthAnything3` (the 2Xplat wrapper): attribute ``model`` -> keys ``model.*`` as in the HF
  ``model.safetensors``, and ``pose_regressor.model.*`` inside a 2Xplat checkpoint. It takes images in [0, 1]
  and returns camera-to-world poses and pixel intrinsics.

Shapes: B scenes, S views, H x W images (multiples of 14), h = H/14, w = W/14, C backbone width.
Cameras use OpenCV axes; the DA3 pose encoding is ``[t(3), quat xyzw(4), fov_h, fov_w]`` of the c2w pose.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from twoxplat.cameras import (
    intrinsics_matrix,
    invert_se3,
    quat_xyzw_to_rotmat,
    rotmat_to_quat_xyzw,
)

PATCH_SIZE = 14
POS_EMBED_GRID = 37  # the pretrained 518x518 grid: pos_embed has 37*37 + 1 tokens
ROPE_BASE = 100.0
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MIN_VIEWS_FOR_REFERENCE = 3
REF_VIEW_STRATEGIES = ("first", "middle", "saddle_balanced", "saddle_sim_range")


# ------------------------------------------------------------------------------------------------- configs
@dataclass(frozen=True)
class DA3Config:
    """One DA3 any-view network. Head ``dim_in``, cam_dec width (2C) and cam_enc width (C) follow from C."""

    embed_dim: int
    depth: int
    num_heads: int
    ffn: str  # "mlp" (ViT-S/B/L) or "swiglu" (ViT-G)
    out_layers: tuple[int, ...]
    alt_start: int  # = qknorm_start = rope_start in every preset
    head_features: int
    head_out_channels: tuple[int, int, int, int]
    mlp_ratio: float = 4.0
    cam_enc_heads: int = 16
    cam_enc_depth: int = 4

    @property
    def global_blocks(self) -> tuple[int, ...]:
        """Absolute-index rule: block i attends across views iff ``i >= alt_start and i % 2 == 1``."""
        return tuple(i for i in range(self.depth) if i >= self.alt_start and i % 2 == 1)


PRESETS: dict[str, DA3Config] = {
    "da3-small": DA3Config(384, 12, 6, "mlp", (5, 7, 9, 11), 4, 64, (48, 96, 192, 384)),
    "da3-base": DA3Config(768, 12, 12, "mlp", (5, 7, 9, 11), 4, 128, (96, 192, 384, 768)),
    "da3-large": DA3Config(1024, 24, 16, "mlp", (11, 15, 19, 23), 8, 256, (256, 512, 1024, 1024)),
    "da3-giant": DA3Config(1536, 40, 24, "swiglu", (19, 27, 33, 39), 13, 256, (256, 512, 1024, 1024)),
    # Tiny configurations of the conformance fixtures (random weights only; not published models).
    "da3-tiny-g": DA3Config(64, 6, 2, "swiglu", (2, 3, 4, 5), 2, 16, (8, 16, 32, 32)),
    "da3-tiny-l": DA3Config(64, 6, 2, "mlp", (2, 3, 4, 5), 2, 16, (8, 16, 32, 32)),
    "da3-tiny-full": DA3Config(64, 6, 2, "mlp", (2, 3, 4, 5), 3, 24, (16, 32, 48, 64)),
}


def get_config(preset: str | DA3Config) -> DA3Config:
    if isinstance(preset, DA3Config):
        return preset
    if preset not in PRESETS:
        raise ValueError(f"unknown DA3 preset {preset!r}; expected one of {', '.join(PRESETS)}")
    return PRESETS[preset]


# ---------------------------------------------------------------------------------------------- backbone
def rope2d(t: Tensor, pos: Tensor) -> Tensor:
    """DA3 2-D RoPE (CroCo convention) on ``t`` ``[B, heads, N, D]`` at integer positions ``pos`` ``[b, N, 2]``.

    Positions are (y, x): the first half of D rotates by y, the second by x, each as
    ``u·cos + rotate_half(u)·sin`` with frequencies ``100^(-2k/(D/2))`` and tables ``[angles, angles]``.
    ``b`` is ``B`` or 1 (broadcast).
    """
    half = t.shape[-1] // 2
    inv_freq = 1.0 / (ROPE_BASE ** (torch.arange(0, half, 2, device=t.device).float() / half))
    angles = torch.outer(torch.arange(int(pos.max()) + 1, device=t.device, dtype=inv_freq.dtype), inv_freq)
    angles = torch.cat([angles, angles], dim=-1).to(t.dtype)
    cos, sin = angles.cos(), angles.sin()

    def rotate(u: Tensor, p: Tensor) -> Tensor:
        c, s = F.embedding(p, cos)[:, None], F.embedding(p, sin)[:, None]
        u1, u2 = u.chunk(2, dim=-1)
        return u * c + torch.cat([-u2, u1], dim=-1) * s

    ty, tx = t.chunk(2, dim=-1)
    return torch.cat([rotate(ty, pos[..., 0]), rotate(tx, pos[..., 1])], dim=-1)


class Attention(nn.Module):
    """Multi-head self-attention with optional per-head q/k LayerNorm (before RoPE) and 2-D RoPE."""

    def __init__(self, dim: int, num_heads: int, qk_norm: bool = False):
        super().__init__()
        self.num_heads = num_heads
        head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = nn.LayerNorm(head_dim, eps=1e-5) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(head_dim, eps=1e-5) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, pos: Tensor | None = None) -> Tensor:
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k = self.q_norm(q), self.k_norm(k)
        if pos is not None:
            q, k = rope2d(q, pos), rope2d(k, pos)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(B, N, C))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float = 1.0):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int, out: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()  # exact erf form
        self.fc2 = nn.Linear(hidden, out or dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class SwiGLU(nn.Module):
    """ViT-G feed-forward: ``w3(silu(a) · b)`` with ``(a, b) = w12(x)``; hidden rounded up to a multiple of 8."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        hidden = (int(hidden * 2 / 3) + 7) // 8 * 8
        self.w12 = nn.Linear(dim, 2 * hidden)
        self.w3 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        a, b = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(a) * b)


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale: ``x += ls1·attn(norm1 x); x += ls2·ffn(norm2 x)``."""

    def __init__(self, dim: int, num_heads: int, *, ffn: str = "mlp", mlp_ratio: float = 4.0,
                 qk_norm: bool = False, norm_eps: float = 1e-6, ls_init: float = 1.0):
        super().__init__()
        hidden = int(dim * mlp_ratio)
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qk_norm=qk_norm)
        self.ls1 = LayerScale(dim, ls_init)
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = SwiGLU(dim, hidden) if ffn == "swiglu" else Mlp(dim, hidden)
        self.ls2 = LayerScale(dim, ls_init)

    def forward(self, x: Tensor, pos: Tensor | None = None) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pos))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, PATCH_SIZE, stride=PATCH_SIZE)

    def forward(self, x: Tensor) -> Tensor:
        """``[N, 3, H, W]`` -> ``[N, h·w, C]`` (row-major patches)."""
        return self.proj(x).flatten(2).transpose(1, 2)


def select_reference_view(cls_tokens: Tensor, strategy: str) -> Tensor:
    """Reference view index ``[B]`` (int64) from the CLS tokens ``[B, S, C]`` entering block ``alt_start - 1``.

    Scores keep the diagonal of ``Ĝ - I`` (quirk 24); ties go to the first index.
    """
    B, S, _ = cls_tokens.shape
    if strategy == "first":
        return torch.zeros(B, dtype=torch.long, device=cls_tokens.device)
    if strategy == "middle":
        return torch.full((B,), S // 2, dtype=torch.long, device=cls_tokens.device)
    unit = F.normalize(cls_tokens, dim=-1)
    sim = unit @ unit.transpose(1, 2) - torch.eye(S, dtype=unit.dtype, device=unit.device)
    if strategy == "saddle_sim_range":
        return (sim.amax(dim=-1) - sim.amin(dim=-1)).argmax(dim=1)
    if strategy != "saddle_balanced":
        raise ValueError(f"unknown ref_view_strategy {strategy!r}; expected one of {REF_VIEW_STRATEGIES}")

    def rescale(m: Tensor) -> Tensor:
        lo, hi = m.amin(dim=1, keepdim=True), m.amax(dim=1, keepdim=True)
        return (m - lo) / (hi - lo + 1e-8)

    scores = [sim.sum(dim=-1) / (S - 1), cls_tokens.norm(dim=-1), unit.var(dim=-1)]
    return sum((rescale(m) - 0.5).abs() for m in scores).argmin(dim=1)


def reference_order(ref: Tensor, num_views: int) -> Tensor:
    """Per-scene view order ``[B, S]``: ``[r, 0, ..., r-1, r+1, ...]``."""
    views = torch.arange(num_views, device=ref.device).expand(ref.shape[0], -1)
    rest = views[views != ref[:, None]].reshape(ref.shape[0], num_views - 1)
    return torch.cat([ref[:, None], rest], dim=1)


def _rope_positions(h: int, w: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """(y, x) RoPE positions ``[1, 1 + h·w, 2]`` for local blocks (patch (r, c) at (r+1, c+1)) and global
    blocks (every patch at (1, 1)); token 0 sits at (0, 0) in both."""
    rows, cols = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    patches = torch.stack([rows.flatten(), cols.flatten()], dim=-1) + 1
    zero = torch.zeros(1, 2, dtype=torch.long, device=device)
    local = torch.cat([zero, patches])[None]
    return local, torch.cat([zero, torch.ones_like(patches)])[None]


@dataclass
class BackboneOutput:
    """Out-layer features in input view order.

    Attributes:
        patch_tokens: one ``[B, S, h·w, 2C]`` per out-layer: cat(last local output, final-norm(current)).
        cam_tokens: one ``[B, S, 2C]`` per out-layer: token 0 of cat(local, current), not normalised.
        ref_view: ``[B]`` int64 reference view, or None when no reference was selected.
    """

    patch_tokens: list[Tensor]
    cam_tokens: list[Tensor]
    ref_view: Tensor | None = None


class VisionTransformer(nn.Module):
    """DINOv2-style ViT with the DA3 changes (``backbone.pretrained``): camera token, alternating local/global
    attention, q/k LayerNorm and 2-D RoPE from ``alt_start``, concatenated out-layer features."""

    def __init__(self, cfg: DA3Config):
        super().__init__()
        C = cfg.embed_dim
        self.cfg = cfg
        self.cls_token = nn.Parameter(torch.zeros(1, 1, C))
        self.camera_token = nn.Parameter(torch.randn(1, 2, C))
        self.pos_embed = nn.Parameter(torch.zeros(1, POS_EMBED_GRID**2 + 1, C))
        self.patch_embed = PatchEmbed(C)
        self.blocks = nn.ModuleList(
            Block(C, cfg.num_heads, ffn=cfg.ffn, mlp_ratio=cfg.mlp_ratio, qk_norm=i >= cfg.alt_start)
            for i in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(C, eps=1e-5)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)

    def interpolate_pos_embed(self, h: int, w: int) -> Tensor:
        """Position embedding ``[1, 1 + h·w, C]``: the 37x37 grid resized bicubically with scale factors
        ``((h + 0.1)/37, (w + 0.1)/37)`` and no antialias (quirk 15); unchanged only for a 37x37 grid."""
        if h == w == POS_EMBED_GRID:
            return self.pos_embed
        pe = self.pos_embed.float()
        M, C = POS_EMBED_GRID, pe.shape[-1]
        grid = pe[:, 1:].reshape(1, M, M, C).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, scale_factor=((h + 0.1) / M, (w + 0.1) / M), mode="bicubic", antialias=False)
        return torch.cat([pe[:, :1], grid.permute(0, 2, 3, 1).reshape(1, h * w, C)], dim=1)

    def prepare_tokens(self, images: Tensor) -> Tensor:
        """ImageNet-normalised ``[B, S, 3, H, W]`` -> tokens ``[B, S, 1 + h·w, C]`` (CLS slot first)."""
        B, S, _, H, W = images.shape
        x = self.patch_embed(images.reshape(B * S, 3, H, W))
        x = torch.cat([self.cls_token.expand(B * S, -1, -1), x], dim=1)
        x = x + self.interpolate_pos_embed(H // PATCH_SIZE, W // PATCH_SIZE).to(x.dtype)
        return x.reshape(B, S, *x.shape[1:])

    def forward(self, images: Tensor, cam_token: Tensor | None = None,
                ref_view_strategy: str = "saddle_balanced") -> BackboneOutput:
        """Args:
            images: ``[B, S, 3, H, W]`` ImageNet-normalised, H and W multiples of 14.
            cam_token: optional ``[B, S, C]`` camera-encoder tokens (pose-conditioned mode; no reordering).
            ref_view_strategy: one of :data:`REF_VIEW_STRATEGIES` (used when S >= 3 and no cam_token).
        """
        cfg = self.cfg
        B, S, _, H, W = images.shape
        if H % PATCH_SIZE or W % PATCH_SIZE:
            raise ValueError(f"DA3 needs image sizes that are multiples of {PATCH_SIZE}, got {H}x{W}")
        h, w = H // PATCH_SIZE, W // PATCH_SIZE
        x = self.prepare_tokens(images)
        N = x.shape[2]
        local_pos, global_pos = _rope_positions(h, w, images.device)
        global_pos = global_pos.repeat(1, S, 1)  # one sequence over all views of a scene
        order = ref = None
        local_x = x
        patch_tokens, cam_tokens = [], []
        for i, block in enumerate(self.blocks):
            if i == cfg.alt_start - 1 and S >= MIN_VIEWS_FOR_REFERENCE and cam_token is None:
                ref = select_reference_view(x[:, :, 0], ref_view_strategy)
                order = reference_order(ref, S)
                x = x[torch.arange(B, device=x.device)[:, None], order]
            if i == cfg.alt_start:
                if cam_token is None:
                    cam_token = torch.cat(
                        [self.camera_token[:, :1].expand(B, 1, -1), self.camera_token[:, 1:].expand(B, S - 1, -1)], 1
                    )
                # Upstream writes token 0 in place, into the tensor that is also the last local output
                # (quirk 20): the local half of an out-layer at a global block alt_start sees the new token.
                x = torch.cat([cam_token[:, :, None].to(x.dtype), x[:, :, 1:]], dim=2)
                local_x = x
            use_rope = i >= cfg.alt_start
            if i in cfg.global_blocks:
                x = block(x.reshape(B, S * N, -1), global_pos if use_rope else None).reshape(B, S, N, -1)
            else:
                x = block(x.reshape(B * S, N, -1), local_pos if use_rope else None).reshape(B, S, N, -1)
                local_x = x
            if i in cfg.out_layers:
                out = torch.cat([local_x, x], dim=-1)
                if order is not None:  # back to input view order
                    out = out[torch.arange(B, device=x.device)[:, None], order.argsort(dim=1)]
                C = x.shape[-1]
                patch_tokens.append(torch.cat([out[:, :, 1:, :C], self.norm(out[:, :, 1:, C:])], dim=-1))
                cam_tokens.append(out[:, :, 0])
        return BackboneOutput(patch_tokens, cam_tokens, ref)


class Backbone(nn.Module):
    """Upstream ``DinoV2`` wrapper: holds the ViT as ``pretrained`` (key prefix ``backbone.pretrained.``)."""

    def __init__(self, cfg: DA3Config):
        super().__init__()
        self.pretrained = VisionTransformer(cfg)

    def forward(self, images: Tensor, cam_token: Tensor | None = None,
                ref_view_strategy: str = "saddle_balanced") -> BackboneOutput:
        return self.pretrained(images, cam_token, ref_view_strategy)


# ------------------------------------------------------------------------------------------ camera codecs
def decode_pose_encoding(pose_enc: Tensor, height: int, width: int) -> tuple[Tensor, Tensor]:
    """DA3 pose encoding ``[..., 9]`` -> (c2w ``[..., 4, 4]``, fxfycxcy ``[..., 4]`` pixels).

    ``R = quat_to_mat(q)`` with the ``2/|q|²`` factor; ``f = (size/2)/max(tan(fov/2), 1e-6)``;
    the principal point is the image centre ``(W/2, H/2)``.
    """
    t, quat, fov_h, fov_w = pose_enc[..., :3], pose_enc[..., 3:7], pose_enc[..., 7], pose_enc[..., 8]
    c2w = torch.zeros(pose_enc.shape[:-1] + (4, 4), dtype=pose_enc.dtype, device=pose_enc.device)
    c2w[..., :3, :3] = quat_xyzw_to_rotmat(quat)
    c2w[..., :3, 3] = t
    c2w[..., 3, 3] = 1.0
    fy = (height / 2.0) / torch.clamp(torch.tan(fov_h / 2.0), min=1e-6)
    fx = (width / 2.0) / torch.clamp(torch.tan(fov_w / 2.0), min=1e-6)
    fxfycxcy = torch.stack([fx, fy, torch.full_like(fx, width / 2.0), torch.full_like(fy, height / 2.0)], -1)
    return c2w, fxfycxcy


def encode_pose(c2w: Tensor, K: Tensor, height: int, width: int) -> Tensor:
    """Camera-encoder input ``[..., 9]`` float32: [c2w translation, quat xyzw of the c2w rotation,
    fov_h = 2·atan((H/2)/fy), fov_w = 2·atan((W/2)/fx)]; cx, cy and skew are ignored."""
    fov_h = 2 * torch.atan((height / 2) / K[..., 1, 1])
    fov_w = 2 * torch.atan((width / 2) / K[..., 0, 0])
    quat = rotmat_to_quat_xyzw(c2w[..., :3, :3])
    return torch.cat([c2w[..., :3, 3], quat, fov_h[..., None], fov_w[..., None]], dim=-1).float()


def normalize_extrinsics_like_api(w2c: Tensor) -> Tensor:
    """The DA3 API's pose normalisation ``[B, S, 4, 4]`` -> ``[B, S, 4, 4]`` (quirk 23).

    ``E_i <- E_i · E_0⁻¹`` (view 0 becomes the identity), then translations are divided by
    ``max(lower median of the camera distances, 0.1)``, view 0's zero distance included.
    """
    out = w2c @ invert_se3(w2c[:, :1])
    dist = invert_se3(out)[..., :3, 3].norm(dim=-1)
    scale = dist.median(dim=-1).values.clamp(min=0.1)
    out = out.clone()
    out[..., :3, 3] = out[..., :3, 3] / scale[:, None, None]
    return out


class CameraDecoder(nn.Module):
    """``cam_dec``: token 0 of the last out-layer ``[B, S, 2C]`` -> pose encoding ``[B, S, 9]``."""

    def __init__(self, dim_in: int):
        super().__init__()
        self.backbone = nn.Sequential(nn.Linear(dim_in, dim_in), nn.ReLU(), nn.Linear(dim_in, dim_in), nn.ReLU())
        self.fc_t = nn.Linear(dim_in, 3)
        self.fc_qvec = nn.Linear(dim_in, 4)
        self.fc_fov = nn.Sequential(nn.Linear(dim_in, 2), nn.ReLU())

    def forward(self, token: Tensor) -> Tensor:
        feat = self.backbone(token).float()
        return torch.cat([self.fc_t(feat), self.fc_qvec(feat), self.fc_fov(feat)], dim=-1)


class CameraEncoder(nn.Module):
    """``cam_enc``: known cameras -> one backbone camera token per view, attending across the views."""

    def __init__(self, dim: int, num_heads: int = 16, depth: int = 4):
        super().__init__()
        self.pose_branch = Mlp(9, dim // 2, dim)
        self.token_norm = nn.LayerNorm(dim, eps=1e-5)
        self.trunk = nn.Sequential(
            *(Block(dim, num_heads, norm_eps=1e-5, ls_init=0.01) for _ in range(depth))
        )
        self.trunk_norm = nn.LayerNorm(dim, eps=1e-5)

    def forward(self, w2c: Tensor, K: Tensor, height: int, width: int) -> Tensor:
        """``w2c`` ``[B, S, 4, 4]`` (OpenCV), ``K`` ``[B, S, 3, 3]`` pixels -> tokens ``[B, S, C]``."""
        tokens = self.token_norm(self.pose_branch(encode_pose(invert_se3(w2c), K, height, width)))
        return self.trunk_norm(self.trunk(tokens))


# ------------------------------------------------------------------------------------------------ DualDPT
def dualdpt_position_embedding(channels: int, h: int, w: int, aspect: float, device=None) -> Tensor:
    """DualDPT sin/cos embedding ``[channels, h, w]`` in float32 (quirks 16/21): the maths of MVP's
    ``dpt_position_embedding``, evaluated as DA3 does (float32 linspace), so each matches its official rounding.

    Cell-centre coordinates of ``[-a/δ, a/δ] x [-1/δ, 1/δ]`` (a = W/H of the image, δ = √(a²+1)),
    ``ω_k = 100^(-k/(c/4))``, channels ``[sin x | cos x | sin y | cos y]``.
    """
    diag = math.sqrt(aspect**2 + 1.0)
    sx, sy = aspect / diag, 1.0 / diag
    xs = torch.linspace(-sx * (w - 1) / w, sx * (w - 1) / w, w, dtype=torch.float32, device=device)
    ys = torch.linspace(-sy * (h - 1) / h, sy * (h - 1) / h, h, dtype=torch.float32, device=device)
    quarter = channels // 4
    omega = torch.arange(quarter, dtype=torch.float32, device=device) / (channels / 4.0)
    omega = 1.0 / 100.0**omega
    ax, ay = xs[:, None] * omega, ys[:, None] * omega  # [w, c/4], [h, c/4]
    ex = torch.cat([ax.sin(), ax.cos()], dim=-1)[None, :, :].expand(h, w, 2 * quarter)
    ey = torch.cat([ay.sin(), ay.cos()], dim=-1)[:, None, :].expand(h, w, 2 * quarter)
    return torch.cat([ex, ey], dim=-1).permute(2, 0, 1)


def _add_pos_embed(x: Tensor, height: int, width: int, ratio: float = 0.1) -> Tensor:
    E = dualdpt_position_embedding(x.shape[1], x.shape[2], x.shape[3], width / height, x.device)
    return x + (ratio * E).to(x.dtype)


class ResidualConvUnit(nn.Module):
    """Textbook residual unit (DualDPT, quirk 21): ``x + conv2(relu(conv1(relu(x))))``."""

    def __init__(self, features: int):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionBlock(nn.Module):
    """``y = top (+ RCU1(lateral)); y = RCU2(y)``; bilinear resize (align_corners) to ``size`` (or x2); 1x1 conv."""

    def __init__(self, features: int, has_lateral: bool = True):
        super().__init__()
        if has_lateral:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, 1)

    def forward(self, top: Tensor, lateral: Tensor | None = None, size: tuple[int, int] | None = None) -> Tensor:
        y = top if lateral is None else top + self.resConfUnit1(lateral)
        y = self.resConfUnit2(y)
        size = size or (2 * y.shape[-2], 2 * y.shape[-1])
        return self.out_conv(F.interpolate(y, size=size, mode="bilinear", align_corners=True))


class _ChannelsLast(nn.Module):
    """Permute between channels-first and channels-last around the aux LayerNorm (no keys)."""

    def __init__(self, to_last: bool):
        super().__init__()
        self.dims = (0, 2, 3, 1) if to_last else (0, 3, 1, 2)

    def forward(self, x: Tensor) -> Tensor:
        return x.permute(*self.dims)


class DualDPT(nn.Module):
    """``head``: depth + ray DPT decoders over the four out-layers (REFERENCE.md §3.1.3)."""

    def __init__(self, dim_in: int, features: int, out_channels: tuple[int, int, int, int]):
        super().__init__()
        F_, half, width = features, features // 2, 32
        o = out_channels
        self.norm = nn.LayerNorm(dim_in, eps=1e-5)
        self.projects = nn.ModuleList(nn.Conv2d(dim_in, c, 1) for c in o)
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(o[0], o[0], 4, stride=4),
            nn.ConvTranspose2d(o[1], o[1], 2, stride=2),
            nn.Identity(),
            nn.Conv2d(o[3], o[3], 3, stride=2, padding=1),
        ])
        s = self.scratch = nn.Module()
        for j, c in enumerate(o, start=1):
            setattr(s, f"layer{j}_rn", nn.Conv2d(c, F_, 3, padding=1, bias=False))
        for suffix in ("", "_aux"):
            for j in range(1, 5):
                setattr(s, f"refinenet{j}{suffix}", FusionBlock(F_, has_lateral=j != 4))
        s.output_conv1 = nn.Conv2d(F_, half, 3, padding=1)
        s.output_conv2 = nn.Sequential(nn.Conv2d(half, width, 3, padding=1), nn.ReLU(), nn.Conv2d(width, 2, 1))
        s.output_conv1_aux = nn.ModuleList(
            nn.Sequential(*(nn.Conv2d(F_ if k % 2 == 0 else half, half if k % 2 == 0 else F_, 3, padding=1)
                            for k in range(5)))
            for _ in range(4)
        )
        # One LayerNorm shared by the four aux branches: files store it once, as output_conv2_aux.0.2.*.
        shared_norm = nn.LayerNorm(width, eps=1e-5)
        s.output_conv2_aux = nn.ModuleList(
            nn.Sequential(nn.Conv2d(half, width, 3, padding=1), _ChannelsLast(True), shared_norm,
                          _ChannelsLast(False), nn.ReLU(), nn.Conv2d(width, 7, 1))
            for _ in range(4)
        )

    def forward(self, patch_tokens: list[Tensor], height: int, width: int) -> dict[str, Tensor]:
        """Args:
            patch_tokens: four ``[B, S, h·w, 2C]`` out-layer features, lowest layer first.
        Returns:
            depth, depth_conf ``[B, S, H, W]``; ray ``[B, S, 8h, 8w, 6]`` (world direction to the depth-1
            point, then the camera centre); ray_conf ``[B, S, 8h, 8w]``.
        """
        B, S = patch_tokens[0].shape[:2]
        h, w = height // PATCH_SIZE, width // PATCH_SIZE
        s = self.scratch
        levels = []
        for j, tokens in enumerate(patch_tokens):
            x = self.norm(tokens.reshape(B * S, h * w, -1)).transpose(1, 2).reshape(B * S, -1, h, w)
            x = _add_pos_embed(self.projects[j](x), height, width)
            levels.append(getattr(s, f"layer{j + 1}_rn")(self.resize_layers[j](x)))
        depth_feat = self._fuse(levels, "")
        ray_feat = self._fuse(levels, "_aux")

        out = F.interpolate(s.output_conv1(depth_feat), size=(height, width), mode="bilinear", align_corners=True)
        out = s.output_conv2(_add_pos_embed(out, height, width))
        # Only the finest aux level feeds the ray output; levels 0-2 of output_conv*_aux are unused upstream.
        ray = _add_pos_embed(s.output_conv1_aux[3](ray_feat), height, width)
        ray = s.output_conv2_aux[3](ray)
        rh, rw = ray.shape[-2:]
        return {
            "depth": out[:, 0].exp().reshape(B, S, height, width),
            "depth_conf": (out[:, 1].exp() + 1).reshape(B, S, height, width),
            "ray": ray[:, :6].permute(0, 2, 3, 1).reshape(B, S, rh, rw, 6),
            "ray_conf": (ray[:, 6].exp() + 1).reshape(B, S, rh, rw),
        }

    def _fuse(self, levels: list[Tensor], suffix: str) -> Tensor:
        s, (l1, l2, l3, l4) = self.scratch, levels
        f = getattr(s, f"refinenet4{suffix}")(l4, size=l3.shape[-2:])
        f = getattr(s, f"refinenet3{suffix}")(f, l3, size=l2.shape[-2:])
        f = getattr(s, f"refinenet2{suffix}")(f, l2, size=l1.shape[-2:])
        return getattr(s, f"refinenet1{suffix}")(f, l1)


# --------------------------------------------------------------------------------------------- networks
class DA3Net(nn.Module):
    """The upstream any-view network (``DepthAnything3Net`` without the GS head).

    With ``prune=True`` only the backbone and camera decoder are built (what 2Xplat keeps); :meth:`prune`
    drops the head and camera encoder of a full network.
    """

    def __init__(self, preset: str | DA3Config = "da3-large", *, prune: bool = False):
        super().__init__()
        self.cfg = cfg = get_config(preset)
        C = cfg.embed_dim
        self.backbone = Backbone(cfg)
        self.head = None if prune else DualDPT(2 * C, cfg.head_features, cfg.head_out_channels)
        self.cam_dec = CameraDecoder(2 * C)
        self.cam_enc = None if prune else CameraEncoder(C, cfg.cam_enc_heads, cfg.cam_enc_depth)

    def prune(self) -> "DA3Net":
        """Delete the DualDPT head and the camera encoder, like 2Xplat's ``prune_layers()``."""
        self.head = None
        self.cam_enc = None
        return self

    def forward(self, images: Tensor, w2c: Tensor | None = None, K: Tensor | None = None, *,
                ref_view_strategy: str = "saddle_balanced", autocast_dtype: torch.dtype | None = None) -> dict:
        """Args:
            images: ``[B, S, 3, H, W]`` ImageNet-normalised, H and W multiples of 14.
            w2c, K: optional known cameras ``[B, S, 4, 4]`` (OpenCV) and ``[B, S, 3, 3]`` pixels: the
                pose-conditioned mode (needs the camera encoder). Normalise them first as the API does
                (:func:`normalize_extrinsics_like_api`).
            ref_view_strategy: see :func:`select_reference_view` (upstream default ``saddle_balanced``).
            autocast_dtype: e.g. ``torch.bfloat16`` to run the backbone under autocast on the images' device,
                CPU included (default None: float32). As upstream, the camera encoder, the camera decoder and
                the DualDPT head always run with autocast disabled, on float32 features, so the camera outputs
                are float32 either way. (2Xplat itself runs DA3 in float32, REFERENCE §1.)
        Returns:
            pose_encoding ``[B, S, 9]``; c2w and w2c ``[B, S, 4, 4]``; K ``[B, S, 3, 3]`` and fxfycxcy
            ``[B, S, 4]`` in pixels at H x W; ref_view ``[B]`` or None; the backbone ``features``; and with a
            head: depth, depth_conf ``[B, S, H, W]``, ray ``[B, S, 8h, 8w, 6]``, ray_conf ``[B, S, 8h, 8w]``.
        """
        H, W = images.shape[-2:]
        cam_token = None
        if w2c is not None:
            if self.cam_enc is None:
                raise ValueError("pose-conditioned DA3 needs the camera encoder, which was pruned")
            with torch.autocast(images.device.type, enabled=False):  # upstream: camera encoder in float32
                cam_token = self.cam_enc(w2c.float(), K.float(), H, W)
        ctx = (
            torch.autocast(images.device.type, dtype=autocast_dtype)
            if autocast_dtype is not None else contextlib.nullcontext()
        )
        with ctx:
            feats = self.backbone(images, cam_token, ref_view_strategy)
        feats = replace(feats, patch_tokens=[t.float() for t in feats.patch_tokens],
                        cam_tokens=[t.float() for t in feats.cam_tokens])
        with torch.autocast(images.device.type, enabled=False):
            pose_enc = self.cam_dec(feats.cam_tokens[-1])
            c2w, fxfycxcy = decode_pose_encoding(pose_enc, H, W)
            out = {"pose_encoding": pose_enc, "c2w": c2w, "w2c": invert_se3(c2w), "fxfycxcy": fxfycxcy,
                   "K": intrinsics_matrix(fxfycxcy), "ref_view": feats.ref_view, "features": feats}
            if self.head is not None:
                out.update(self.head(feats.patch_tokens, H, W))
        return out


class DepthAnything3(nn.Module):
    """2Xplat's geometry expert: images in [0, 1] -> c2w and pixel intrinsics.

    Holds the network as ``model`` (keys ``model.*``; ``pose_regressor.model.*`` inside TwoExpertModel).
    Defaults follow the 2Xplat copy: pruned (backbone + cam_dec), reference strategy ``middle``, fp32.
    """

    def __init__(self, preset: str | DA3Config = "da3-giant", *, prune: bool = True,
                 ref_view_strategy: str = "middle", autocast_dtype: torch.dtype | None = None):
        super().__init__()
        self.model = DA3Net(preset, prune=prune)
        self.ref_view_strategy = ref_view_strategy
        self.autocast_dtype = autocast_dtype

    @property
    def cfg(self) -> DA3Config:
        return self.model.cfg

    def prune(self) -> "DepthAnything3":
        self.model.prune()
        return self

    def normalize(self, images: Tensor) -> Tensor:
        """``[..., 3, H, W]`` RGB in [0, 1] -> ImageNet-normalised ``(x - mean) / std``."""
        mean = torch.tensor(IMAGENET_MEAN, dtype=images.dtype, device=images.device).reshape(3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=images.dtype, device=images.device).reshape(3, 1, 1)
        return (images - mean) / std

    def forward(self, images: Tensor) -> dict:
        """``images`` ``[B, S, 3, H, W]`` in [0, 1] (H, W multiples of 14) -> the :class:`DA3Net` outputs
        (``c2w`` ``[B, S, 4, 4]`` camera-to-world OpenCV, ``fxfycxcy`` ``[B, S, 4]`` pixels, cx = W/2, ...)."""
        return self.model(self.normalize(images), ref_view_strategy=self.ref_view_strategy,
                          autocast_dtype=self.autocast_dtype)
