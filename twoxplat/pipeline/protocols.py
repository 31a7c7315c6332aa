"""The paper's benchmark protocols (REFERENCE.md §7): DL3DV 6/12/24 views and RE10K 6 views at 224².

For every scene of a fixed context/target index file (the user passes its path; the official files are listed in
:data:`PROTOCOLS`), the frames are preprocessed with the paper's resize-to-cover + centre crop
(:func:`twoxplat.io.preprocess.resize_crop`) and evaluated in up to three settings:

* ``posed`` ("GT pose + K"): the appearance expert (MVP) sees the context images with the ground-truth cameras,
  both normalised with 2Xplat's average-context-camera frame and L∞ scale; targets are rendered from the
  ground-truth target cameras;
* ``pose-free``: the geometry expert (DA3) sees context **and** target images; its cameras are normalised by the
  predicted context cameras; MVP sees the context images with the predicted context cameras; targets are rendered
  from the predicted target cameras (predicted intrinsics unless ``pose_free_intrinsics="gt"``);
* ``pose-free+epa`` ("†"): as pose-free, then evaluation-time pose alignment of the target cameras
  (:mod:`twoxplat.experts.refinement.epa`; 2Xplat variant by default) before the final renders, which come from the
  final poses.

Metrics: PSNR / SSIM / LPIPS-VGG per target image (averaged over all target images; every scene has the same
number of targets), and, when the geometry expert runs, pose AUC@5/10/20 of the predicted **context** cameras
against the ground truth in both protocols of §7.4 (V1 YoNoSplat, the one the paper compares with; V2 VGGT).

Dataset layouts read (``<root>`` is what the user passes; the files are read by :mod:`twoxplat.io.datasets`):

* ``opencv``: ``<root>/<scene key>/opencv_cameras.json`` (Long-LRM / DL3DV-benchmark format): ``{"frames": [{
  "file_path": path relative to the scene folder (or to ``<root>``), "fx", "fy", "cx", "cy": pixels of the stored image,
  "w2c": 4x4 world-to-camera, OpenCV axes, optional "w", "h"}, ...]}``; frame indices of the index file index
  ``frames`` in file order. Used for DL3DV, and for RE10K converted to per-scene folders.
* ``chunks``: pixelSplat-family RE10K: ``<root>/index.json`` (or ``<root>/test/index.json``) mapping scene key ->
  ``.torch`` chunk file (relative to that index.json); a chunk is a list of ``{"key", "images": [encoded JPEG
  uint8 tensors], "cameras": [N, 18] = fx/W, fy/H, cx/W, cy/H, 2 unused, w2c 3x4 row-major}``.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor

from twoxplat import __version__, console
from twoxplat.cameras import intrinsics_matrix, intrinsics_vector, invert_se3, normalize_scene
from twoxplat.errors import BadInputError, MissingWeightsError, UsageError, bad_input
from twoxplat.io.atomic import atomic_path, check_writable
from twoxplat.io.datasets import (
    DL3DV_CAMERAS,
    chunk_image,
    find_chunk_index,
    opencv_image,
    pixelsplat_cameras,
    read_chunk,
    read_opencv_cameras,
)
from twoxplat.io.images import load_image
from twoxplat.io.preprocess import resize_crop
from twoxplat.metrics import image as image_metrics
from twoxplat.metrics import pose as pose_metrics
from twoxplat.experts.refinement.epa import VARIANTS, EPAConfig, gaussian_renderer, optimize_poses, parameter_frame
from twoxplat.runtime import resolve_device, resolve_precision

SETTINGS = ("posed", "pose-free", "pose-free+epa")
#: Row labels in the layout of the paper's tables (REFERENCE §1.3).
LABELS = {"posed": "GT pose + K", "pose-free": "pose-free", "pose-free+epa": "pose-free \u2020 (EPA)"}


@dataclass(frozen=True)
class Protocol:
    """One benchmark: dataset, official index file name, view counts, resolution."""

    name: str
    dataset: str
    index_file: str
    context_views: int
    target_views: int = 8
    resolution: int = 224


PROTOCOLS = {
    "dl3dv-6v": Protocol("dl3dv-6v", "dl3dv", "dl3dv_start_0_distance_50_ctx_6v_tgt_8v.json", 6),
    "dl3dv-12v": Protocol("dl3dv-12v", "dl3dv", "dl3dv_start_0_distance_100_ctx_12v_tgt_8v.json", 12),
    "dl3dv-24v": Protocol("dl3dv-24v", "dl3dv", "dl3dv_start_0_distance_150_ctx_24v_tgt_8v.json", 24),
    "re10k-6v": Protocol("re10k-6v", "re10k", "re10k_ctx_6v_tgt_8v.json", 6),
}


@dataclass
class ProtocolConfig:
    settings: tuple[str, ...] = SETTINGS
    epa: str = "2xplat"  #: EPA variant of the † row
    epa_iterations: int = 100
    epa_lr: float | None = None  #: default: the variant's (2xplat 1e-4)
    pose_free_intrinsics: str = "pred"  #: pred (pred_pose_pred_intr, the default) | gt (pred_pose_gt_intr)
    max_scenes: int | None = None  #: evaluate only the first N scenes of the index (file order)
    resolution: int | None = None  #: override the protocol's 224 (e.g. a multiple of 112 for tiny tests)
    precision: str = "auto"  #: MVP autocast: auto (bf16 on CUDA, the official inference; fp32 on CPU) | fp32 | bf16
    lpips: bool = True
    lpips_weights: Path | None = None
    vgg_weights: Path | None = None
    checkpoint: str | None = None  #: 2Xplat checkpoint (both experts) or an MVP checkpoint
    geometry_checkpoint: str | None = None  #: DA3 weights when ``checkpoint`` holds only MVP
    backend: str = "auto"
    device: str = "auto"
    overwrite: bool = False
    seed: int = 0


@dataclass
class ProtocolModels:
    """The experts a protocol runs: MVP (``appearance(images, c2w, fxfycxcy) -> MVPOutput``) and optionally DA3
    (``run_da3_and_normalize``-compatible); ``sources`` describes them for the JSON."""

    appearance: torch.nn.Module
    geometry: torch.nn.Module | None = None
    sources: dict[str, Any] = field(default_factory=dict)


def load_models(config: ProtocolConfig, device: torch.device) -> ProtocolModels:
    """The default model factory: MVP from ``checkpoint``, DA3 from ``geometry_checkpoint`` or ``checkpoint``.

    A checkpoint without a DA3 network (e.g. ``mvp_dl3dv_lr.pt``) and no ``geometry_checkpoint`` leaves the
    geometry expert out: only the posed setting can run then (said in a warning).
    """
    from twoxplat.experts.geometry.da3.load import load_da3
    from twoxplat.experts.appearance.mvp.load import load_mvp

    if not config.checkpoint:
        raise MissingWeightsError("--protocol needs --checkpoint (a 2Xplat checkpoint such as 2xplat_dl3dv_lr.pt, "
                                  "or an MVP checkpoint plus --geometry-checkpoint)")
    appearance = load_mvp(config.checkpoint, device=device)
    geometry, source = None, config.geometry_checkpoint or config.checkpoint
    try:
        geometry, _ = load_da3(source)
        geometry = geometry.to(device)
    except BadInputError as exc:
        if config.geometry_checkpoint:
            raise
        console.warn(f"no geometry expert in {source} ({exc}); only the posed setting can run")
    return ProtocolModels(appearance, geometry, {"appearance": config.checkpoint,
                                                 "geometry": source if geometry is not None else None})


# ------------------------------------------------------------------------------------------------- inputs
def load_index(path: Path, protocol: Protocol) -> dict[str, dict[str, list[int]]]:
    """``{scene key: {"context": [...], "target": [...]}}`` from an index file (or a folder holding the official
    one). Also accepts the 2Xplat loader's list form ``[{"scene_name": key, "context": ..., "target": ...}]``.
    Scenes whose context count differs from the protocol's are an error (the model's view count is fixed)."""
    path = Path(path)
    if path.is_dir():
        path = path / protocol.index_file
    if not path.is_file():
        raise bad_input(path, f"index file not found (the official one for {protocol.name} is {protocol.index_file})")
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise bad_input(path, f"not a readable JSON index ({exc})") from None
    if isinstance(data, list):
        data = {item.get("scene_name"): item for item in data if isinstance(item, dict)}
    if not isinstance(data, dict) or not data:
        raise bad_input(path, "expected {scene: {'context': [...], 'target': [...]}}")
    index = {}
    for key, item in data.items():
        if not isinstance(item, dict) or "context" not in item or "target" not in item:
            raise bad_input(path, f"scene {key!r} has no 'context'/'target' lists")
        ctx, tgt = [int(i) for i in item["context"]], [int(i) for i in item["target"]]
        if len(ctx) != protocol.context_views:
            raise bad_input(path, f"scene {key!r} has {len(ctx)} context views; {protocol.name} needs "
                                  f"{protocol.context_views}")
        index[str(key)] = {"context": ctx, "target": tgt}
    return index


@dataclass
class Frames:
    """Selected frames of one scene: images ``[H, W, 3]`` (uint8 or float in [0, 1]), ``w2c`` ``[n, 4, 4]`` and
    ``K`` ``[n, 3, 3]`` float64 in pixels of each stored image."""

    images: list[np.ndarray]
    w2c: Tensor
    K: Tensor


def _opencv_frames(scene_dir: Path, indices: list[int]) -> Frames:
    path = scene_dir / DL3DV_CAMERAS
    _, cameras = read_opencv_cameras(path)
    if max(indices) >= len(cameras):
        raise bad_input(path, f"has {len(cameras)} frames but the index asks for frame {max(indices)}")
    images = [load_image(opencv_image(scene_dir, cameras.names[i])) for i in indices]
    return Frames(images, cameras.w2c[indices], cameras.K[indices])


def _chunk_frames(index_path: Path, key: str, indices: list[int], cache: dict) -> Frames:
    if "index" not in cache:
        cache["index"] = json.loads(index_path.read_text())
    chunk = index_path.parent / cache["index"][key]
    if cache.get("chunk_path") != chunk:
        cache["chunk"] = {item["key"]: item for item in read_chunk(chunk)}
        cache["chunk_path"] = chunk
    item = cache["chunk"].get(key)
    if item is None:
        raise bad_input(chunk, f"scene {key!r} is not in this chunk")
    images = [chunk_image(item["images"][i]) for i in indices]
    w2c, fxfycxcy = pixelsplat_cameras(item["cameras"][indices], [img.shape[1::-1] for img in images])
    return Frames(images, w2c, intrinsics_matrix(fxfycxcy))


class Dataset:
    """Reads scenes of either layout (see the module docstring) from ``root``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise bad_input(self.root, "dataset root not found")
        self.chunk_index = find_chunk_index(self.root)
        self._cache: dict = {}
        self._chunk_keys: set[str] | None = None

    def has(self, key: str) -> bool:
        if (self.root / key / DL3DV_CAMERAS).is_file():
            return True
        if self.chunk_index is None:
            return False
        if self._chunk_keys is None:
            self._chunk_keys = set(json.loads(self.chunk_index.read_text()))
        return key in self._chunk_keys

    def order(self, keys: list[str]) -> list[str]:
        """``keys`` grouped by chunk file (stable), so each pixelSplat chunk is read once."""
        if self.chunk_index is None:
            return list(keys)
        chunks = json.loads(self.chunk_index.read_text())
        return sorted(keys, key=lambda k: "" if self.layout(k) == "opencv" else str(chunks[k]))

    def layout(self, key: str) -> str:
        return "opencv" if (self.root / key / DL3DV_CAMERAS).is_file() else "chunks"

    def frames(self, key: str, indices: list[int]) -> Frames:
        if self.layout(key) == "opencv":
            return _opencv_frames(self.root / key, indices)
        return _chunk_frames(self.chunk_index, key, indices, self._cache)


def preprocess(frames: Frames, size: int) -> tuple[Tensor, Tensor]:
    """The paper's preprocessing of every frame: images ``[n, 3, S, S]`` float32 in [0, 1], K ``[n, 3, 3]`` f64."""
    out = [resize_crop(img, K, size) for img, K in zip(frames.images, frames.K)]
    return torch.stack([o[0] for o in out]), torch.stack([o[1] for o in out])


# ----------------------------------------------------------------------------------------------- one scene
def _metrics(preds: list[Tensor], gts: Tensor, lpips_model) -> list[dict[str, float | None]]:
    rows = []
    with torch.no_grad():
        for pred, gt in zip(preds, gts):
            pred, gt = pred.detach().float().clamp(0, 1).cpu(), gt.float().cpu()
            row = {"psnr": image_metrics.finite_or_none(float(image_metrics.psnr(pred, gt))),
                   "ssim": float(image_metrics.ssim(pred, gt)), "lpips": None}
            if lpips_model is not None:
                dev = next(lpips_model.parameters()).device
                row["lpips"] = float(lpips_model(pred[None].to(dev), gt[None].to(dev))[0])
            rows.append(row)
    return rows


def _gaussians(models: ProtocolModels, images: Tensor, c2w: Tensor, fxfycxcy: Tensor, autocast) -> Any:
    """MVP on one scene in the normalised frame: images ``[V, 3, S, S]``, c2w ``[V, 4, 4]``, fxfycxcy ``[V, 4]``."""
    device = next(models.appearance.parameters()).device
    with torch.no_grad():
        out = models.appearance(images[None].to(device), c2w[None].float().to(device),
                                fxfycxcy[None].float().to(device), autocast_dtype=autocast)
    return out.gaussians.to_gaussians(0)


def evaluate_scene(
    key: str, frames: Frames, ctx: list[int], tgt: list[int], models: ProtocolModels, config: ProtocolConfig,
    size: int, lpips_model, autocast,
) -> dict[str, Any]:
    """All settings on one scene; ``frames`` holds the context frames followed by the target frames."""
    V = len(ctx)
    images, K = preprocess(frames, size)
    c2w = invert_se3(frames.w2c)
    gt_ctx, gt_tgt, _ = normalize_scene(c2w[:V], c2w[V:])
    fxfycxcy = intrinsics_vector(K)
    ctx_img, tgt_img = images[:V], images[V:]
    sizes = [(size, size)] * len(tgt)
    row: dict[str, Any] = {"scene": key, "context": ctx, "target": tgt, "seconds": {}}
    bg = (1.0, 1.0, 1.0)

    def render_from(g, w2c: Tensor, fx: Tensor) -> list[Tensor]:
        render = gaussian_renderer(g, intrinsics_matrix(fx.double()), sizes, None, bg, config.backend)
        with torch.no_grad():
            return render(w2c.float().to(g.means.device))

    if "posed" in config.settings:
        start = time.perf_counter()
        g = _gaussians(models, ctx_img, gt_ctx, fxfycxcy[:V], autocast)
        row["posed"] = _metrics(render_from(g, invert_se3(gt_tgt), fxfycxcy[V:]), tgt_img, lpips_model)
        row["seconds"]["posed"] = time.perf_counter() - start
    if models.geometry is None or not ({"pose-free", "pose-free+epa"} & set(config.settings)):
        return row

    from twoxplat.experts.geometry.da3.normalize import run_da3_and_normalize

    start = time.perf_counter()
    device = next(models.geometry.parameters()).device
    with torch.no_grad():
        pred = run_da3_and_normalize(models.geometry, ctx_img[None].to(device), tgt_img[None].to(device))
    p_ctx, p_tgt = pred["input_c2w"][0].double().cpu(), pred["target_c2w"][0].double().cpu()
    if config.pose_free_intrinsics == "gt":
        f_ctx, f_tgt = fxfycxcy[:V], fxfycxcy[V:]
    else:
        f_ctx, f_tgt = pred["input_fxfycxcy"][0].double().cpu(), pred["target_fxfycxcy"][0].double().cpu()
    g = _gaussians(models, ctx_img, p_ctx, f_ctx, autocast)
    row["seconds"]["geometry+appearance"] = time.perf_counter() - start
    v1 = pose_metrics.yonosplat_pose_errors(p_ctx, gt_ctx)  # float32, view by view, as the official evaluator
    v2 = pose_metrics.relative_pose_errors(p_ctx, gt_ctx)
    row["pose"] = {"v1_scene_error_deg": float(v1["scene_err"]), "v2_pair_errors_deg": v2["pair_err"].tolist()}
    if "pose-free" in config.settings:
        row["pose-free"] = _metrics(render_from(g, invert_se3(p_tgt), f_tgt), tgt_img, lpips_model)
    if "pose-free+epa" in config.settings:
        start = time.perf_counter()
        epa = EPAConfig(variant=config.epa, iterations=config.epa_iterations, lr=config.epa_lr,
                        loss="mse+lpips" if config.epa == "yonosplat" and lpips_model is not None else "mse")
        norm = None if config.epa == "2xplat" else parameter_frame(config.epa, p_ctx)
        render = gaussian_renderer(g, intrinsics_matrix(f_tgt), sizes, norm, bg, config.backend)
        w2c0 = invert_se3(p_tgt)
        if norm is not None:
            w2c0 = invert_se3(norm.apply(p_tgt[None])[0])
        gts = [t.to(g.means.device) for t in tgt_img]
        result = optimize_poses(render, w2c0.float().to(g.means.device), gts, epa, lpips_model)
        row["pose-free+epa"] = _metrics(result.renders, tgt_img, lpips_model)
        row["epa_loss"] = {"first": result.losses[0], "final": result.losses[-1]}
        row["seconds"]["epa"] = time.perf_counter() - start
    return row


# --------------------------------------------------------------------------------------------------- main
def _mean(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    if not vals or len(vals) != len(values):
        return None
    return image_metrics.finite_or_none(float(np.mean(vals)))


def summarize(rows: list[dict], settings: tuple[str, ...]) -> dict[str, Any]:
    """Per setting: mean PSNR / SSIM / LPIPS over all target images (None if any PSNR is infinite or LPIPS is
    missing); pose AUCs (V1 over scenes, V2 over pooled pairs)."""
    out: dict[str, Any] = {}
    for s in settings:
        images = [m for r in rows for m in r.get(s, [])]
        if images:
            out[s] = {k: _mean([m[k] for m in images]) for k in ("psnr", "ssim", "lpips")} | {"images": len(images)}
    poses = [r["pose"] for r in rows if "pose" in r]
    if poses:
        v1 = pose_metrics.auc_trapezoid([p["v1_scene_error_deg"] for p in poses], pose_metrics.V1_THRESHOLDS)
        pairs = torch.tensor([e for p in poses for e in p["v2_pair_errors_deg"]], dtype=torch.float64)
        v2 = pose_metrics.auc_histogram(pairs, pose_metrics.V2_THRESHOLDS)
        out["pose_auc"] = {
            "views": "context views (predicted vs ground truth)", "scenes": len(poses),
            "precision": "V1 float32 view by view (the official evaluator's bits); V2 float64",
            "v1_yonosplat": {f"auc@{t}": a for t, a in zip(pose_metrics.V1_THRESHOLDS, v1)},
            "v2_vggt": {f"auc@{t}": a for t, a in zip(pose_metrics.V2_THRESHOLDS, v2)},
        }
    return out


def run_protocol(
    name: str,
    data_root: Path,
    index: Path,
    output: Path | None = None,
    config: ProtocolConfig | None = None,
    models: ProtocolModels | None = None,
    model_factory: Callable[[ProtocolConfig, torch.device], ProtocolModels] = load_models,
) -> dict[str, Any]:
    """Run benchmark ``name`` (:data:`PROTOCOLS`) on ``data_root`` with the scenes and frames of ``index``.

    ``models`` (or ``model_factory(config, device)``, by default :func:`load_models` from the checkpoints) gives
    the experts. Writes ``output`` (JSON) when given. Scenes of the index missing from the dataset are skipped
    and listed; none found is an error.
    """
    config = config or ProtocolConfig()
    if name not in PROTOCOLS:
        raise UsageError(f"--protocol {name!r}: expected one of {', '.join(PROTOCOLS)}")
    unknown = [s for s in config.settings if s not in SETTINGS]
    if unknown or not config.settings:
        raise UsageError(f"--settings: expected a comma-separated subset of {', '.join(SETTINGS)}")
    if config.epa not in VARIANTS:
        raise UsageError(f"--epa {config.epa!r}: expected one of {', '.join(VARIANTS)}")
    resolve_precision(config.precision, "cpu")  # only its check of the name; the device decides later
    if config.pose_free_intrinsics not in ("pred", "gt"):
        raise UsageError(f"pose-free intrinsics must be pred or gt, got {config.pose_free_intrinsics!r}")
    protocol = PROTOCOLS[name]
    size = config.resolution or protocol.resolution
    if output is not None:
        check_writable(output, config.overwrite, inputs=[index, data_root])
    scenes = load_index(index, protocol)
    dataset = Dataset(data_root)
    keys = list(scenes)[: config.max_scenes] if config.max_scenes else list(scenes)
    present = [k for k in keys if dataset.has(k)]
    missing = [k for k in keys if k not in set(present)]
    if not present:
        raise bad_input(data_root, f"none of the {len(keys)} scenes of the index is here (e.g. {keys[0]!r}; "
                                   f"expected <root>/<scene>/{DL3DV_CAMERAS} or a pixelSplat index.json)")
    if missing:
        console.warn(f"{len(missing)} of {len(keys)} scenes of the index are not in {data_root}; skipped")
    device = resolve_device(config.device)
    models = models or model_factory(config, device)
    settings = tuple(s for s in config.settings if s == "posed" or models.geometry is not None)
    if settings != tuple(config.settings):
        console.warn("no geometry expert: the pose-free settings are skipped")
    config = ProtocolConfig(**{**asdict(config), "settings": settings})
    lpips_model, lpips_reason = None, "disabled (--no-lpips)" if not config.lpips else None
    if config.lpips:
        from twoxplat.metrics.lpips import load_lpips_vgg

        try:
            lpips_model = load_lpips_vgg(config.vgg_weights, config.lpips_weights, device)
        except MissingWeightsError as exc:
            lpips_reason = str(exc)
            console.warn(f"LPIPS is not computed (and the yonosplat EPA uses MSE only): {lpips_reason}")
    autocast = resolve_precision(config.precision, device)

    rows = []
    start = time.perf_counter()
    for key in console.track(dataset.order(present), f"{name} scenes", unit="scenes"):
        item = scenes[key]
        frames = dataset.frames(key, item["context"] + item["target"])
        rows.append(evaluate_scene(key, frames, item["context"], item["target"], models, config, size,
                                   lpips_model, autocast))
    summary = summarize(rows, settings)
    result = {
        "protocol": {
            **asdict(protocol), "resolution": size, "index": str(index), "data_root": str(data_root),
            "layout": sorted({dataset.layout(k) for k in present}),
            "preprocessing": "resize to cover (Pillow LANCZOS, Python round) + centre square crop, /255",
            "normalisation": "2Xplat average context camera, translations / max |component| (GT and predicted "
                             "cameras independently)",
            "background": "white", "pose_free_intrinsics": config.pose_free_intrinsics,
            "appearance_autocast": "bf16" if autocast is not None else "fp32", "geometry_precision": "fp32",
            "psnr": image_metrics.PSNR_PROTOCOL, "ssim": image_metrics.SSIM_PROTOCOL,
            "lpips": "vgg v0.1" if lpips_model is not None else None, "lpips_unavailable": lpips_reason,
            "averaging": "mean over all target images",
            "epa": EPAConfig(variant=config.epa, iterations=config.epa_iterations, lr=config.epa_lr,
                             loss="mse+lpips" if config.epa == "yonosplat" and lpips_model is not None else "mse",
                             ).record() | {"initial_poses": "geometry-expert prediction (normalised frame)"},
            "pose_auc": {"v1": pose_metrics.V1_PROTOCOL, "v2": pose_metrics.V2_PROTOCOL},
        },
        "models": models.sources, "settings": list(settings), "scenes": len(rows), "missing_scenes": missing,
        "summary": summary, "per_scene": rows, "seed": config.seed, "seconds": time.perf_counter() - start,
        "versions": {"twoxplat": __version__, "python": platform.python_version(), "torch": torch.__version__},
    }
    if output is not None:
        with atomic_path(output, overwrite=config.overwrite) as tmp:
            tmp.write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")
        console.log(f"wrote {output}")
    return result
