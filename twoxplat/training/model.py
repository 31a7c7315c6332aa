"""The joint 2Xplat model: geometry expert (DA3) + appearance expert (MVP) + rasteriser, end to end (REFERENCE §1.1).

:class:`TwoExpertModel` keeps the official ``state_dict`` layout: the MVP modules at the root (``image_tokenizer.*``,
``stage1.*``, ..., ``dpt_head.*``) and the geometry expert under ``pose_regressor.model.*``. So the official
``2xplat_*.pt`` EMA dicts load into it strictly, and its own checkpoints load in ``poses`` (``load_da3``) and
``splat`` (``load_mvp``) unchanged.

Shapes: B scenes, V context (input) views, T target views, H × W model images. Cameras are camera-to-world
``[.., 4, 4]`` with OpenCV axes and ``fxfycxcy`` in pixels of the H × W images.
"""

from __future__ import annotations

import types
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from twoxplat.cameras import invert_se3, intrinsics_matrix, normalize_scene
from twoxplat.errors import UsageError, bad_input
from twoxplat.experts.appearance.mvp import load as mvp_load
from twoxplat.experts.appearance.mvp import model as mvp
from twoxplat.experts.geometry.da3 import load as da3_load
from twoxplat.experts.geometry.da3 import model as da3
from twoxplat.experts.geometry.da3.normalize import normalize_predicted_cameras
from twoxplat.experts.checkpoints import LoadReport, load_into, read_state_dict
from twoxplat.experts.appearance.mvp.decode import DecodedGaussians

CAMERA_MODES = ("pred_pose_pred_intr", "pred_pose_gt_intr", "gt_pose_gt_intr")
#: Rendering constants of the official code (REFERENCE §4.5): white background, near 0.01, far 1e6.
NEAR_PLANE, FAR_PLANE = 0.01, 1e6
BACKGROUND = (1.0, 1.0, 1.0)


@dataclass
class Batch:
    """One training batch. Ground-truth cameras are in each scene's own world frame (normalised in the model).

    Attributes:
        context_images ``[B, V, 3, H, W]``, target_images ``[B, T, 3, H, W]``: RGB in [0, 1].
        context_c2w ``[B, V, 4, 4]``, target_c2w ``[B, T, 4, 4]``: GT camera-to-world, OpenCV axes.
        context_fxfycxcy ``[B, V, 4]``, target_fxfycxcy ``[B, T, 4]``: GT pixels at H × W.
        scenes: scene names; context_index / target_index: frame indices ``[B, V]`` / ``[B, T]`` (int64).
    """

    context_images: Tensor
    target_images: Tensor
    context_c2w: Tensor
    target_c2w: Tensor
    context_fxfycxcy: Tensor
    target_fxfycxcy: Tensor
    scenes: list[str]
    context_index: Tensor
    target_index: Tensor

    def to(self, device: torch.device | str) -> "Batch":
        return Batch(**{f.name: v.to(device) if isinstance(v := getattr(self, f.name), Tensor) else v
                        for f in fields(self)})

    def select(self, index: slice) -> "Batch":
        """The scenes ``index`` of the batch (e.g. one data-parallel rank's share)."""
        return Batch(**{f.name: getattr(self, f.name)[index] for f in fields(self)})


@dataclass
class JointOutput:
    """Result of :meth:`TwoExpertModel.forward`.

    Attributes:
        renders: ``[B, T, 3, H, W]`` targets rendered at the cameras used (predicted by default).
        pred_c2w ``[B, V+T, 4, 4]``, pred_fxfycxcy ``[B, V+T, 4]``: predicted cameras, normalised by the predicted
            context views (scale detached), at H × W.
        gt_c2w ``[B, V+T, 4, 4]``, gt_fxfycxcy ``[B, V+T, 4]``: GT cameras normalised by the GT context views.
        gaussians: decoded Gaussians ``N = V·H·W`` per scene, in the normalised frame of the cameras used.
        alphas: ``[B, T, 1, H, W]`` accumulated opacity of the renders.
    """

    renders: Tensor
    alphas: Tensor
    pred_c2w: Tensor
    pred_fxfycxcy: Tensor
    gt_c2w: Tensor
    gt_fxfycxcy: Tensor
    gaussians: DecodedGaussians


def geometry_size(height: int, width: int) -> tuple[int, int]:
    """The DA3 input size: the nearest multiple of 14 per side (the model size itself at 224²)."""
    return (max(1, round(height / da3.PATCH_SIZE)) * da3.PATCH_SIZE,
            max(1, round(width / da3.PATCH_SIZE)) * da3.PATCH_SIZE)


def render_targets(gaussians: DecodedGaussians, c2w: Tensor, fxfycxcy: Tensor, height: int, width: int,
                   backend: str = "auto") -> tuple[Tensor, Tensor]:
    """Render every target of every scene with its view-dependent opacity (white background, float32).

    Args:
        c2w: ``[B, T, 4, 4]`` target camera-to-world in the Gaussians' frame; fxfycxcy ``[B, T, 4]`` pixels.
    Returns:
        colours ``[B, T, 3, H, W]`` and alphas ``[B, T, 1, H, W]``.
    """
    from twoxplat.render import rasterization

    B, T = c2w.shape[:2]
    opacity = torch.sigmoid(gaussians.opacity_logits(c2w[..., :3, 3]))  # [B, T, N]
    viewmats, Ks = invert_se3(c2w), intrinsics_matrix(fxfycxcy)
    background = torch.tensor(BACKGROUND, dtype=torch.float32, device=c2w.device).expand(T, 3)
    colors, alphas = [], []
    for b in range(B):
        rgb, alpha, _ = rasterization(
            gaussians.means[b], gaussians.quats[b], gaussians.log_scales[b].exp(), opacity[b], gaussians.sh[b],
            viewmats[b], Ks[b], width, height, near_plane=NEAR_PLANE, far_plane=FAR_PLANE,
            sh_degree=int(round(gaussians.sh.shape[-2] ** 0.5)) - 1, backgrounds=background, backend=backend,
        )
        colors.append(rgb.permute(0, 3, 1, 2))
        alphas.append(alpha.permute(0, 3, 1, 2))
    return torch.stack(colors), torch.stack(alphas)


class TwoExpertModel(mvp.MVP):
    """MVP (modules at the root, official key layout) plus the DA3 geometry expert as ``pose_regressor``.

    Args:
        geometry: the pruned :class:`~twoxplat.experts.geometry.da3.model.DepthAnything3` wrapper (reference strategy ``middle``).
        config: the MVP architecture.
        camera_mode: one of :data:`CAMERA_MODES` (``pred_pose_pred_intr``: predicted cameras drive MVP and the
            renderer, the official default).
        render_backend: rasteriser backend (``auto``: gsplat on CUDA when installed, else the CPU backend).
    """

    def __init__(self, geometry: da3.DepthAnything3, config: mvp.MVPConfig = mvp.MVP_2XPLAT, *,
                 camera_mode: str = "pred_pose_pred_intr", render_backend: str = "auto") -> None:
        if camera_mode not in CAMERA_MODES:
            raise UsageError(f"camera mode {camera_mode!r}: expected one of {', '.join(CAMERA_MODES)}")
        super().__init__(config)
        self.pose_regressor = geometry
        self.camera_mode = camera_mode
        self.render_backend = render_backend

    def predict_cameras(self, images: Tensor, num_inputs: int) -> tuple[Tensor, Tensor]:
        """DA3 on all ``[B, V+T, 3, H, W]`` images, fp32 without autocast -> normalised c2w ``[B, V+T, 4, 4]``
        (scale detached) and fxfycxcy ``[B, V+T, 4]`` rescaled to H × W."""
        B, S, _, H, W = images.shape
        gh, gw = geometry_size(H, W)
        if (gh, gw) != (H, W):  # the official 224² setting never resizes (quirk 10)
            images = F.interpolate(images.flatten(0, 1), size=(gh, gw), mode="bilinear", antialias=True,
                                   align_corners=False).unflatten(0, (B, S))
        with torch.autocast(images.device.type, enabled=False):
            pred = self.pose_regressor(images.float())
        out = normalize_predicted_cameras(pred["c2w"], pred["fxfycxcy"], num_inputs, (W / gw, H / gh),
                                          detach_scale=True)
        c2w, fxfycxcy = out["input_c2w"], out["input_fxfycxcy"]
        if out["target_c2w"] is not None:
            c2w, fxfycxcy = torch.cat([c2w, out["target_c2w"]], 1), torch.cat([fxfycxcy, out["target_fxfycxcy"]], 1)
        return c2w, fxfycxcy

    def forward(self, batch: Batch, autocast_dtype: torch.dtype | None = None,  # type: ignore[override]
                dpt_chunk: int | None = None) -> JointOutput:
        """The §1.1 flow: DA3 on context + target views -> normalised predicted cameras -> MVP on the context
        views -> render the targets at their (predicted) cameras.

        ``autocast_dtype`` (e.g. bf16 on CUDA) applies to MVP only; DA3, the camera maths and the renderer stay fp32.
        """
        V = batch.context_images.shape[1]
        H, W = batch.context_images.shape[-2:]
        images = torch.cat([batch.context_images, batch.target_images], dim=1)
        pred_c2w, pred_fx = self.predict_cameras(images, V)
        gt_ctx, gt_tgt, _ = normalize_scene(batch.context_c2w.float(), batch.target_c2w.float())
        gt_c2w = torch.cat([gt_ctx, gt_tgt], dim=1)
        gt_fx = torch.cat([batch.context_fxfycxcy, batch.target_fxfycxcy], dim=1).float()

        c2w = gt_c2w if self.camera_mode == "gt_pose_gt_intr" else pred_c2w
        fx = pred_fx if self.camera_mode == "pred_pose_pred_intr" else gt_fx
        out = mvp.MVP.forward(self, batch.context_images, c2w[:, :V], fx[:, :V], dpt_chunk=dpt_chunk,
                              autocast_dtype=autocast_dtype)
        renders, alphas = render_targets(out.gaussians, c2w[:, V:], fx[:, V:], H, W, self.render_backend)
        return JointOutput(renders=renders, alphas=alphas, pred_c2w=pred_c2w, pred_fxfycxcy=pred_fx,
                           gt_c2w=gt_c2w, gt_fxfycxcy=gt_fx, gaussians=out.gaussians)


# ------------------------------------------------------------------------------------------ construction
def build_model(*, geometry: str | None = None, appearance: str | None = None, init: str | None = None,
                from_scratch: bool = False, geometry_preset: str | None = None,
                appearance_config: mvp.MVPConfig | None = None, camera_mode: str = "pred_pose_pred_intr",
                render_backend: str = "auto") -> tuple[TwoExpertModel, dict[str, str]]:
    """Build the joint model and load its weights (strict key checks).

    Args:
        geometry: DA3 weights (HF folder / ``model.safetensors`` / ``da3_*.safetensors`` / a 2Xplat ``.pt``).
        appearance: MVP weights (``mvp_dl3dv_lr.pt`` or the appearance half of a 2Xplat checkpoint).
        init: a whole 2Xplat checkpoint (official ``2xplat_*.pt`` or one written by ``finetune``), loaded last.
        from_scratch: random initialisation (PyTorch defaults, as the official code) of whatever is not given.
        geometry_preset, appearance_config: architectures; inferred from the weights when omitted.
    Returns:
        the model (train mode) and ``{"geometry": source, "appearance": source}`` for the run record.
    """
    # a hub id's 2Xplat file is the first choice of both experts: asking as the appearance expert finds it
    init_state = read_state_dict(init, hint=mvp_load.WEIGHTS_HINT, expert="appearance") if init else None
    sources = {"geometry": "random init", "appearance": "random init"}
    if geometry is None and init is None and not from_scratch:
        raise UsageError("no geometry-expert weights: pass --geometry CKPT or --init CKPT (or --from-scratch)")
    if appearance is None and init is None and not from_scratch:
        raise UsageError("no appearance-expert weights: pass --appearance CKPT or --init CKPT (or --from-scratch)")

    if init_state is not None and geometry_preset is None:
        try:
            geometry_preset = da3_load.infer_preset(da3_load.network_state(init_state))
        except ValueError as err:
            raise bad_input(init, f"not a 2Xplat checkpoint with a geometry expert ({err})") from None
    if geometry is not None:
        geo, _ = da3_load.load_da3(geometry, geometry_preset)
        sources["geometry"] = str(geometry)
    else:
        geo = da3.DepthAnything3(geometry_preset or "da3-large", prune=True)
    app_state = read_state_dict(appearance, hint=mvp_load.WEIGHTS_HINT, expert="appearance") if appearance else None
    if appearance_config is None:
        state = app_state or init_state
        appearance_config = mvp_load.config_for_state(state) if state else mvp.MVP_2XPLAT
    model = TwoExpertModel(geo.train(), appearance_config, camera_mode=camera_mode, render_backend=render_backend)
    if app_state is not None:
        mvp_load.load_mvp_state(model, app_state, source=str(appearance))
        sources["appearance"] = str(appearance)
    if init_state is not None:
        load_joint_state(model, init_state, source=str(init))
        sources = {"geometry": str(init), "appearance": str(init)}
    return model.train(), sources


def tiny_model(seed: int = 0) -> TwoExpertModel:
    """The tiny architecture of the conformance fixtures (DA3 ``da3-tiny-g`` + ``MVP_TINY``), randomly initialised
    with ``seed``, for tests and quick benchmarks. The fov biases get +1 (as in the fixture) so that the ReLU'd
    field-of-view outputs, and so the focal lengths, start finite."""
    torch.manual_seed(seed)
    model = TwoExpertModel(da3.DepthAnything3("da3-tiny-g"), mvp.MVP_TINY)
    with torch.no_grad():
        model.pose_regressor.model.cam_dec.fc_fov[0].bias += 1.0
    return model


def load_joint_state(model: TwoExpertModel, state: dict[str, Tensor], source: str | None = None) -> LoadReport:
    """Strictly load a whole 2Xplat state dict (``pose_regressor.model.*`` + MVP keys); the pruned DA3 head and
    camera encoder, the giant GS head and ``loss_computer.*`` training extras are ignored."""
    ignore = mvp_load.TRAINING_EXTRAS + tuple(f"pose_regressor.model.{p}" for p in da3_load.PRUNED_KEYS + da3_load.GS_HEAD_KEYS)
    return load_into(model, state, ignore=ignore, source=source)


# ------------------------------------------------------------------------------------ activation checkpoints
#: Modules recomputed in the backward pass: every transformer block of both experts and the MVP DPT fusion blocks
#: (full-size DA3-L + MVP step, 6 + 6 views at 224², fp32 CPU: 5.1 GiB peak RSS instead of 12.6 GiB).
CHECKPOINTED = (da3.Block, mvp.Block, mvp.FusionBlock)


def _checkpointed_forward(self: nn.Module, *args, **kwargs):
    if not torch.is_grad_enabled():
        return type(self).forward(self, *args, **kwargs)
    return checkpoint(type(self).forward, self, *args, use_reentrant=False, **kwargs)


def enable_activation_checkpointing(model: nn.Module) -> int:
    """Recompute the activations of every :data:`CHECKPOINTED` module in the backward pass (patched per instance,
    so module names and state_dict keys do not change). Returns the number of modules patched."""
    count = 0
    for module in model.modules():
        if isinstance(module, CHECKPOINTED):
            module.forward = types.MethodType(_checkpointed_forward, module)
            count += 1
    return count


def disable_activation_checkpointing(model: nn.Module) -> None:
    for module in model.modules():
        if isinstance(module, CHECKPOINTED) and "forward" in module.__dict__:
            del module.forward

