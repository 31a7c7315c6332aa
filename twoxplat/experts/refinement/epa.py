"""Evaluation-time pose alignment (EPA): fit target cameras to their images with the Gaussians frozen.

Two parametrisations (REFERENCE.md §6), both run by :func:`optimize_poses`:

* ``"2xplat"`` (official 2Xplat ``pose_optimization``): per target, the c2w rotation as a quaternion ``q`` (xyzw,
  normalised at every step) and the camera centre ``t``; ``c2w = [R(q/|q|) | t]``; Adam, lr 1e-4; MSE.
* ``"yonosplat"`` (YoNoSplat / NoPoSplat ``test_step_align``): zero-initialised twists ``[rho, theta]`` per
  target; the render sees ``se3_exp([rho, theta]) @ w2c`` (a left perturbation, in camera coordinates); after each
  Adam step the twist is folded into ``w2c`` and reset to zero (Adam's moments persist); Adam, lr 5e-3;
  MSE + 0.05·LPIPS-VGG.

Everything runs in the frame of the cameras handed in, so the learning rates are in its units: the official
code runs in its normalised frames (2Xplat: average input camera, L∞ scale; YoNoSplat: first input camera,
max pairwise distance). :func:`align_cameras` takes a :class:`~twoxplat.cameras.SceneNormalization` for that.

Renders are ``[3, H, W]`` RGB in ``[0, 1]``. A renderer is any ``render(w2c [T, 4, 4]) -> list of T [3, H_i, W_i]``
that re-evaluates everything that depends on the camera (view-dependent colour and opacity) from ``w2c``.

Difference from the official 2Xplat EPA: its returned image is the render of the last forward pass, i.e. of the
poses *before* the final Adam step; here the final renders and losses come from the final poses (one extra render
after the loop), as YoNoSplat does.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import torch
from torch import Tensor

from twoxplat import console
from twoxplat.cameras import (
    Cameras,
    SceneNormalization,
    camera_centers,
    invert_se3,
    quat_xyzw_to_rotmat,
    rotation_angle,
    rotmat_to_quat_xyzw,
    first_camera_normalization,
    scene_normalization,
    se3_exp,
)
from twoxplat.gaussians import Gaussians
from twoxplat.metrics.image import fill_masked, masked_mean, ssim

VARIANTS = ("2xplat", "yonosplat")
LOSSES = ("mse", "mse+lpips", "l1+ssim")
#: Per-variant defaults of the official code: learning rate and loss.
DEFAULTS = {"2xplat": {"lr": 1e-4, "loss": "mse"}, "yonosplat": {"lr": 5e-3, "loss": "mse+lpips"}}
#: YoNoSplat's LPIPS weight in its DL3DV / RE10K training (and alignment) loss.
LPIPS_WEIGHT = 0.05
PARAMETRISATION = {
    "2xplat": "per target: c2w rotation quaternion (xyzw, normalised every step) + camera centre",
    "yonosplat": "per target: left se(3) twist [rho, theta] on w2c, folded into w2c and reset to 0 after every step",
}

Renderer = Callable[[Tensor], list[Tensor]]
#: ``perceptual(pred [B, 3, H, W], gt [B, 3, H, W]) -> [B]`` distances (e.g. LPIPS-VGG).
Perceptual = Callable[[Tensor, Tensor], Tensor]


@dataclass
class EPAConfig:
    """Settings of one alignment run; ``None`` fields take the variant's official default (:data:`DEFAULTS`)."""

    variant: str = "2xplat"  #: 2xplat | yonosplat
    iterations: int = 100
    lr: float | None = None
    loss: str | None = None  #: mse | mse+lpips | l1+ssim
    lpips_weight: float | None = None
    ssim_weight: float = 0.2  #: λ of l1+ssim, ``(1-λ)·L1 + λ·(1-SSIM)``

    def resolved(self) -> "EPAConfig":
        """A copy with every default filled in; raises ``ValueError`` on unknown names."""
        if self.variant not in VARIANTS:
            raise ValueError(f"EPA variant must be one of {VARIANTS}, got {self.variant!r}")
        d = DEFAULTS[self.variant]
        loss = self.loss or d["loss"]
        if loss not in LOSSES:
            raise ValueError(f"EPA loss must be one of {LOSSES}, got {loss!r}")
        if self.iterations < 0:
            raise ValueError(f"EPA iterations must be >= 0, got {self.iterations}")
        weight = LPIPS_WEIGHT if self.lpips_weight is None else self.lpips_weight
        return EPAConfig(
            variant=self.variant, iterations=self.iterations, lr=self.lr if self.lr is not None else d["lr"],
            loss=loss, lpips_weight=weight if loss == "mse+lpips" else 0.0, ssim_weight=self.ssim_weight,
        )

    def record(self) -> dict:
        """The settings for a metrics / sidecar JSON."""
        c = self.resolved()
        return {
            "variant": c.variant, "parametrisation": PARAMETRISATION[c.variant], "iterations": c.iterations,
            "optimizer": "Adam", "lr": c.lr, "loss": c.loss, "lpips_weight": c.lpips_weight,
            "ssim_weight": c.ssim_weight if c.loss == "l1+ssim" else None,
            "intrinsics": "fixed", "gaussians": "frozen",
            "final_render": "re-rendered from the final poses (the official 2Xplat EPA returns the render before "
                            "the last step)",
        }


@dataclass
class EPAResult:
    """Outcome of :func:`optimize_poses`.

    Attributes:
        w2c: ``[T, 4, 4]`` aligned world-to-camera (detached), in the frame of the input cameras.
        renders: T final renders ``[3, H_i, W_i]`` from ``w2c`` (detached).
        losses: loss before each of the ``iterations`` steps, then the loss of the final poses (length iters + 1).
        per_target_mse: ``[T]`` MSE of the final renders.
        seconds: wall-clock time of the loop and the final render.
    """

    w2c: Tensor
    renders: list[Tensor]
    losses: list[float] = field(default_factory=list)
    per_target_mse: Tensor | None = None
    seconds: float = 0.0


# ---------------------------------------------------------------------------------------- parametrisations
def quat_center_from_w2c(w2c: Tensor) -> tuple[Tensor, Tensor]:
    """2Xplat parameters of ``w2c`` ``[..., 4, 4]``: c2w rotation quaternion ``[..., 4]`` (xyzw, w >= 0) and the
    camera centre ``[..., 3]``."""
    c2w = invert_se3(w2c)
    return rotmat_to_quat_xyzw(c2w[..., :3, :3]), c2w[..., :3, 3]


def w2c_from_quat_center(q_xyzw: Tensor, center: Tensor) -> Tensor:
    """``[..., 4, 4]`` world-to-camera from a c2w quaternion ``[..., 4]`` (xyzw, any norm) and a centre ``[..., 3]``.

    ``c2w = [R(q/|q|) | center]``; differentiable in both.
    """
    R = quat_xyzw_to_rotmat(torch.nn.functional.normalize(q_xyzw, dim=-1))
    c2w = torch.cat([R, center[..., :, None]], dim=-1)
    bottom = torch.zeros(c2w.shape[:-2] + (1, 4), dtype=c2w.dtype, device=c2w.device)
    bottom[..., 0, 3] = 1.0
    return invert_se3(torch.cat([c2w, bottom], dim=-2))


def perturb_left(w2c: Tensor, tau: Tensor) -> Tensor:
    """YoNoSplat pose update ``se3_exp(tau) @ w2c``: ``tau`` ``[..., 6]`` = [rho (translation), theta (rotation)]
    in camera coordinates, ``w2c`` ``[..., 4, 4]``."""
    return se3_exp(tau) @ w2c


# --------------------------------------------------------------------------------------------------- loss
def image_loss(
    preds: Sequence[Tensor],
    targets: Sequence[Tensor],
    kind: str = "mse",
    perceptual: Perceptual | None = None,
    lpips_weight: float = LPIPS_WEIGHT,
    ssim_weight: float = 0.2,
    masks: Sequence[Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    """Photometric loss of renders vs images, both sequences of ``[3, H_i, W_i]`` in ``[0, 1]``.

    ``mse``: mean squared error; ``mse+lpips``: + ``lpips_weight``·LPIPS (``perceptual`` required);
    ``l1+ssim``: ``(1-λ)·L1 + λ·(1-SSIM)``. The loss is the mean over views of the per-view loss (for equal sizes
    this is the official mean over all pixels). ``masks`` (optional, ``[H_i, W_i]`` bool, True = kept): the masked
    pixels weigh nothing, means are over the kept pixels, and SSIM and LPIPS see the render there in both images
    (:func:`~twoxplat.metrics.image.fill_masked`). Returns ``(loss [], per-view MSE [T] detached)``.
    """
    per_view, mses = [], []
    for i, (pred, gt) in enumerate(zip(preds, targets)):
        mask = None if masks is None else masks[i]
        if mask is not None:
            gt = fill_masked(pred, gt, mask)
        mse = masked_mean((pred - gt).square(), mask)
        mses.append(mse.detach())
        if kind == "mse":
            value = mse
        elif kind == "mse+lpips":
            if perceptual is None:
                raise ValueError("loss mse+lpips needs a perceptual model")
            value = mse + lpips_weight * perceptual(pred[None], gt[None])[0]
        elif kind == "l1+ssim":
            value = (1 - ssim_weight) * masked_mean((pred - gt).abs(), mask)
            value = value + ssim_weight * (1 - ssim(pred, gt, mask=mask).to(pred.dtype))
        else:
            raise ValueError(f"loss must be one of {LOSSES}, got {kind!r}")
        per_view.append(value)
    return torch.stack(per_view).mean(), torch.stack(mses)


# ---------------------------------------------------------------------------------------------------- EPA
def optimize_poses(render: Renderer, w2c_init: Tensor, targets: Sequence[Tensor], config: EPAConfig | None = None,
                   perceptual: Perceptual | None = None, masks: Sequence[Tensor] | None = None) -> EPAResult:
    """Align ``T`` cameras to their images with a frozen scene.

    Args:
        render: ``render(w2c [T, 4, 4]) -> T renders [3, H_i, W_i]``, differentiable w.r.t. ``w2c``.
        w2c_init: ``[T, 4, 4]`` initial world-to-camera, OpenCV axes; its dtype is the parameters' dtype.
        targets: T ground-truth images ``[3, H_i, W_i]`` in ``[0, 1]``.
        config: variant, iterations, lr, loss (:class:`EPAConfig`; defaults are the variant's official ones).
        perceptual: LPIPS-like model for the ``mse+lpips`` loss.
        masks: optional ``[H_i, W_i]`` bool per target (True = kept): masked pixels count nowhere (:func:`image_loss`).
    Returns:
        :class:`EPAResult` with the final poses and the renders re-rendered from them.
    """
    c = (config or EPAConfig()).resolved()
    targets = [t.detach() for t in targets]
    w2c_init = w2c_init.detach()
    if len(targets) != w2c_init.shape[0]:
        raise ValueError(f"{w2c_init.shape[0]} cameras but {len(targets)} target images")

    def loss_of(preds: list[Tensor]) -> tuple[Tensor, Tensor]:
        return image_loss(preds, targets, c.loss, perceptual, c.lpips_weight, c.ssim_weight, masks)

    start = time.perf_counter()
    losses: list[float] = []
    with console.progress(f"EPA ({c.variant})", c.iterations, "steps") as advance:
        if c.variant == "2xplat":
            q, center = (p.clone().requires_grad_(True) for p in quat_center_from_w2c(w2c_init))
            optimizer = torch.optim.Adam([q, center], lr=c.lr)
            for _ in range(c.iterations):
                loss, _ = loss_of(render(w2c_from_quat_center(q, center)))
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                losses.append(float(loss.detach()))
                advance(status=f"loss {losses[-1]:.4g}")
            w2c = w2c_from_quat_center(q, center).detach()
        else:
            tau = torch.zeros(w2c_init.shape[0], 6, dtype=w2c_init.dtype, device=w2c_init.device,
                              requires_grad=True)
            optimizer = torch.optim.Adam([tau], lr=c.lr)
            w2c = w2c_init.clone()
            for _ in range(c.iterations):
                loss, _ = loss_of(render(perturb_left(w2c, tau)))
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                with torch.no_grad():
                    w2c = perturb_left(w2c, tau)
                    tau.zero_()
                losses.append(float(loss.detach()))
                advance(status=f"loss {losses[-1]:.4g}")
    with torch.no_grad():
        renders = [r.detach() for r in render(w2c)]
        final, mse = loss_of(renders)
    losses.append(float(final))
    return EPAResult(w2c=w2c, renders=renders, losses=losses, per_target_mse=mse,
                     seconds=time.perf_counter() - start)


def gaussian_renderer(
    gaussians: Gaussians,
    K: Tensor,
    sizes: Sequence[tuple[int, int]],
    normalization: SceneNormalization | None = None,
    background: Sequence[float] | None = (1.0, 1.0, 1.0),
    backend: str = "auto",
) -> Renderer:
    """A :data:`Renderer` of frozen Gaussians for cameras with fixed intrinsics.

    Args:
        gaussians: the scene (world frame), not optimised.
        K: ``[T, 3, 3]`` intrinsics in pixels; sizes: T ``(width, height)``.
        normalization: when given, the poses handed to the renderer live in this normalised frame and are mapped
            to the world (differentiably) before rendering, so EPA's learning rates are in normalised units.
        background: RGB behind the Gaussians (white as in 2Xplat).
    View-dependent opacity and colour are re-evaluated from each camera's centre at every call.
    """
    from twoxplat.render.scene import render_gaussians

    g = Gaussians(
        means=gaussians.means.detach(), quats=gaussians.quats.detach(), log_scales=gaussians.log_scales.detach(),
        opacity_logits=gaussians.opacity_logits.detach(), sh=gaussians.sh.detach(),
        opacity_sh=None if gaussians.opacity_sh is None else gaussians.opacity_sh.detach(),
    )
    dtype, device = g.means.dtype, g.means.device
    widths = torch.tensor([int(s[0]) for s in sizes])
    heights = torch.tensor([int(s[1]) for s in sizes])
    K = K.to(device=device, dtype=dtype)
    if normalization is not None:
        normalization = SceneNormalization(frame=normalization.frame.to(device=device, dtype=dtype),
                                           scale=normalization.scale.to(device=device, dtype=dtype))

    def render(w2c: Tensor) -> list[Tensor]:
        if normalization is not None:
            w2c = invert_se3(normalization.invert(invert_se3(w2c)[None])[0])
        cams = Cameras(names=[str(i) for i in range(len(sizes))], w2c=w2c.to(device=device, dtype=dtype), K=K,
                       width=widths, height=heights)
        out = render_gaussians(g, cams, background=background, render_mode="RGB", backend=backend, device=device)
        return [img.permute(2, 0, 1) for img in out["rgb"]]

    return render


def align_cameras(
    gaussians: Gaussians,
    cameras: Cameras,
    images: Sequence[Tensor],
    config: EPAConfig | None = None,
    normalization: SceneNormalization | None = None,
    perceptual: Perceptual | None = None,
    background: Sequence[float] | None = (1.0, 1.0, 1.0),
    backend: str = "auto",
    masks: Sequence[Tensor] | None = None,
) -> tuple[Cameras, EPAResult]:
    """EPA of every camera in ``cameras`` against ``images`` (T ``[3, H_i, W_i]`` at the cameras' sizes), the
    pixels outside ``masks`` (optional, ``[H_i, W_i]`` bool each, True = kept) ignored.

    The pose parameters live in ``normalization``'s frame when given (see :func:`gaussian_renderer`), else in the
    world frame. Returns the aligned cameras (world frame, float64, intrinsics unchanged) and the
    :class:`EPAResult` (its ``w2c`` in the parameter frame).
    """
    sizes = list(zip(cameras.width.tolist(), cameras.height.tolist()))
    for i, (img, (w, h)) in enumerate(zip(images, sizes)):
        if tuple(img.shape) != (3, h, w):
            raise ValueError(f"image {i} is {tuple(img.shape)}, expected (3, {h}, {w}) for {cameras.names[i]}")
    dtype = gaussians.means.dtype
    render = gaussian_renderer(gaussians, cameras.K, sizes, normalization, background, backend)
    w2c = cameras.w2c.double()
    if normalization is not None:
        w2c = invert_se3(normalization.apply(invert_se3(w2c)[None])[0])
    images = [img.to(device=gaussians.means.device, dtype=dtype) for img in images]
    result = optimize_poses(render, w2c.to(device=gaussians.means.device, dtype=dtype), images, config, perceptual,
                            masks)
    aligned = result.w2c.double().cpu()
    if normalization is not None:
        aligned = invert_se3(normalization.invert(invert_se3(aligned)[None])[0])
    out = Cameras(names=list(cameras.names), w2c=aligned, K=cameras.K.clone(), width=cameras.width.clone(),
                  height=cameras.height.clone())
    return out, result


def parameter_frame(variant: str, context_c2w: Tensor) -> SceneNormalization:
    """The normalised frame the official code aligns in, from the context cameras ``[V, 4, 4]`` c2w: 2Xplat's
    average camera with the L∞ scale, or YoNoSplat's first camera with the max pairwise distance."""
    if variant not in VARIANTS:
        raise ValueError(f"EPA variant must be one of {VARIANTS}, got {variant!r}")
    return scene_normalization(context_c2w) if variant == "2xplat" else first_camera_normalization(context_c2w)


def pose_change(w2c_before: Tensor, w2c_after: Tensor) -> tuple[Tensor, Tensor]:
    """Per camera: rotation change in degrees ``[T]`` and camera-centre displacement ``[T]`` (world units)."""
    R = w2c_after[..., :3, :3] @ w2c_before[..., :3, :3].transpose(-1, -2)
    dist = (camera_centers(w2c_after) - camera_centers(w2c_before)).norm(dim=-1)
    return torch.rad2deg(rotation_angle(R)), dist
