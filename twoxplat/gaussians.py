"""The in-memory Gaussian scene shared by every stage (stored on disk as an INRIA-layout .ply).

Parameters are kept pre-activation, exactly as the INRIA PLY stores them, so a PLY round trip is lossless.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import math

import torch
from torch import Tensor

from twoxplat.cameras import rotmat_to_quat_wxyz
from twoxplat.sh import rotate_sh

#: Real SH constant of band 0; RGB = 0.5 + SH_C0 * f_dc.
SH_C0 = 0.28209479177387814
#: The metadata key (in the .ply header) of the rasterize mode a splat was fitted in: classic | antialiased.
MODE_KEY = "rasterize_mode"


@dataclass
class Gaussians:
    """N 3D Gaussians in a world frame (the frame of the COLMAP model they were made from).

    Attributes:
        means: ``[N, 3]`` centres.
        quats: ``[N, 4]`` rotations, wxyz, not necessarily unit (the renderer normalises).
        log_scales: ``[N, 3]`` log standard deviations (the renderer applies ``exp``).
        opacity_logits: ``[N]`` static opacity logit (INRIA ``opacity``; ``sigmoid`` gives alpha). With
            view-dependent opacity this is the sphere average ``SH_C0 * a_0`` of the opacity SH logit.
        sh: ``[N, K, 3]`` colour SH coefficients, coefficient-major with RGB last, ``K = (degree + 1)²``;
            ``sh[:, 0]`` is INRIA ``f_dc``. Colour = ``max(Σ_k sh_k Y_k(dir) + 0.5, 0)``.
        opacity_sh: optional ``[N, M]`` view-dependent opacity SH coefficients (MVP, ``M = 9`` for degree 2);
            the opacity logit seen from camera centre C is ``Σ_m a_m Y_m(normalize(mean - C))``.
        metadata: JSON-serialisable facts (producer, context views, seed, frame), stored in the PLY header.
    """

    means: Tensor
    quats: Tensor
    log_scales: Tensor
    opacity_logits: Tensor
    sh: Tensor
    opacity_sh: Tensor | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        checks = {
            "means": (self.means, (n, 3)),
            "quats": (self.quats, (n, 4)),
            "log_scales": (self.log_scales, (n, 3)),
            "opacity_logits": (self.opacity_logits, (n,)),
        }
        for name, (t, shape) in checks.items():
            if tuple(t.shape) != shape:
                raise ValueError(f"Gaussians.{name} has shape {tuple(t.shape)}, expected {shape}")
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise ValueError(f"Gaussians.sh has shape {tuple(self.sh.shape)}, expected ({n}, K, 3)")
        k = self.sh.shape[1]
        if int(round(k**0.5)) ** 2 != k or k > 16:
            raise ValueError(f"Gaussians.sh has {k} coefficients; expected (degree+1)^2 for degree 0-3")
        if self.opacity_sh is not None and (self.opacity_sh.ndim != 2 or self.opacity_sh.shape[0] != n):
            raise ValueError(f"Gaussians.opacity_sh has shape {tuple(self.opacity_sh.shape)}, expected ({n}, M)")

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def sh_degree(self) -> int:
        return int(round(self.sh.shape[1] ** 0.5)) - 1

    @property
    def opacity_sh_degree(self) -> int | None:
        if self.opacity_sh is None:
            return None
        return int(round(self.opacity_sh.shape[1] ** 0.5)) - 1

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> "Gaussians":
        def move(t: Tensor | None) -> Tensor | None:
            return None if t is None else t.to(device=device, dtype=dtype or t.dtype)

        return replace(
            self, means=move(self.means), quats=move(self.quats), log_scales=move(self.log_scales),
            opacity_logits=move(self.opacity_logits), sh=move(self.sh), opacity_sh=move(self.opacity_sh),
        )

    def subset(self, mask: Tensor) -> "Gaussians":
        """Gaussians selected by a boolean mask or index tensor ``[N]``."""
        return replace(
            self, means=self.means[mask], quats=self.quats[mask], log_scales=self.log_scales[mask],
            opacity_logits=self.opacity_logits[mask], sh=self.sh[mask],
            opacity_sh=None if self.opacity_sh is None else self.opacity_sh[mask],
        )


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a ⊗ b`` of wxyz quaternions ``[..., 4]`` (rotation ``b`` first, then ``a``)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def transform_gaussians(g: Gaussians, rotation: Tensor, translation: Tensor, scale: float) -> Gaussians:
    """Apply the similarity ``x' = scale · R · x + t`` to Gaussians.

    Args:
        rotation: ``[3, 3]`` R; translation: ``[3]`` t; scale: positive factor.
    Means move, log-scales shift by ``log(scale)``, rotations are left-multiplied by R, and the colour and opacity SH
    are re-expressed in the new frame so view-dependent effects follow the camera directions.
    """
    R = rotation.to(g.means)
    t = translation.to(g.means)
    q_R = rotmat_to_quat_wxyz(R.to(torch.float64)).to(g.quats)
    return replace(
        g,
        means=scale * g.means @ R.T + t,
        quats=quat_multiply(q_R.expand_as(g.quats), g.quats),
        log_scales=g.log_scales + math.log(scale),
        sh=rotate_sh(g.sh, R),
        opacity_sh=None if g.opacity_sh is None else rotate_sh(g.opacity_sh[..., None], R)[..., 0],
    )
