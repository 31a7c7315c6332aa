"""Eval stage: renders vs ground-truth images (PSNR, SSIM, LPIPS-VGG) and a COLMAP model vs a reference one
(pose AUC in both protocols, relative-pose errors, Sim(3)-aligned camera-centre errors) -> metrics.json.

The JSON records the protocol next to the numbers (REFERENCE.md §7.3-7.4, §12.3): SSIM form, LPIPS net (or
why it is null), resolutions, image names, AUC variant labels, precision and library versions. Non-finite
values (the infinite PSNR of identical images) are written as ``null``.
"""

from __future__ import annotations

import json
import platform
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
import pycolmap
import torch

from twoxplat import __version__, console
from twoxplat.cameras import invert_se3, scaled_size
from twoxplat.errors import MissingWeightsError, UsageError, bad_input
from twoxplat.io.atomic import atomic_path, check_writable
from twoxplat.io.colmap import find_model_dir, read_poses
from twoxplat.io.images import image_size, list_images, load_image
from twoxplat.io.masks import KEEP_RULE, check_folder, kept, load_mask
from twoxplat.io.preprocess import RESIZE_FILTER, resize_area
from twoxplat.io import figures
from twoxplat.metrics import image as image_metrics
from twoxplat.metrics import pose as pose_metrics
from twoxplat.metrics.lpips import load_lpips_vgg
from twoxplat.pipeline.render import check_scale
from twoxplat.runtime import resolve_device


@dataclass
class EvalConfig:
    lpips_weights: Path | None = None  #: LPIPS v0.1 heads ``vgg.pth`` (file or folder)
    vgg_weights: Path | None = None  #: torchvision ``vgg16-397923af.pth`` (file or folder)
    lpips: bool = True  #: compute LPIPS when its weights are found
    resolution: int | None = None  #: score at this long side (both images resized, RESIZE_FILTER; never upsampled)
    downscale: float | None = None  #: or with each side of the ground truth divided by this (>= 1)
    #: folder of keep masks of the ground-truth images, DIR/<image name>.png (:mod:`twoxplat.io.masks`): PSNR and SSIM
    #: over the kept pixels; LPIPS of the images with the masked pixels of the ground truth set to the render's
    masks: str | None = None
    #: with an output JSON, also draw OUTPUT_contact_sheet.png (renders | photos | errors) and OUTPUT_poses.png
    figures: bool = True
    device: str = "auto"
    overwrite: bool = False
    seed: int = 0


def figure_paths(output: Path) -> dict[str, Path]:
    """The PNGs ``eval -o OUTPUT.json`` draws beside its JSON: ``contact_sheet`` and ``pose_plot``."""
    output = Path(output)
    return {"contact_sheet": output.with_name(f"{output.stem}_contact_sheet.png"),
            "pose_plot": output.with_name(f"{output.stem}_poses.png")}


# ------------------------------------------------------------------------------------------------- images
def match_images(renders: Path, images: Path) -> tuple[list[tuple[str, str]], list[str], list[str]]:
    """Pair files of two folders by relative path without extension (``a.png`` matches ``a.jpg``).

    Returns ``[(render_name, gt_name)]`` in ground-truth name order, unmatched render names, unmatched GT names.
    The ``alpha/`` and ``depth/`` side outputs of ``2xplat render`` in the renders folder are not renders.
    """
    def by_stem(folder: Path, skip: tuple[str, ...] = ()) -> dict[str, str]:
        stems: dict[str, str] = {}
        for name in list_images(folder):
            if name.startswith(skip):
                continue
            stem = str(PurePosixPath(name).with_suffix(""))
            if stem in stems:
                raise bad_input(folder, f"{stems[stem]!r} and {name!r} have the same name; keep only one")
            stems[stem] = name
        return stems

    pred, gt = by_stem(renders, skip=("alpha/", "depth/")), by_stem(images)
    pairs = [(pred[s], gt[s]) for s in sorted(gt, key=gt.get) if s in pred]
    unmatched_pred = sorted(pred[s] for s in pred if s not in gt)
    unmatched_gt = sorted(gt[s] for s in gt if s not in pred)
    if not pairs:
        raise bad_input(
            renders, f"no render has the name of a ground-truth image in {images} "
            f"(e.g. {next(iter(pred.values()))!r} vs {next(iter(gt.values()))!r})",
        )
    return pairs, unmatched_pred, unmatched_gt


def _some(names: list[str], k: int = 3) -> str:
    """``[a, b, c, ...]`` for a log line."""
    return "[" + ", ".join(names[:k]) + (", ..." if len(names) > k else "") + "]"


def _stats(values: list[float]) -> dict[str, float | None]:
    arr = np.asarray(values, dtype=np.float64)
    return {
        "mean": image_metrics.finite_or_none(float(arr.mean())),
        "std": image_metrics.finite_or_none(float(arr.std())) if np.isfinite(arr).all() else None,
        "median": image_metrics.finite_or_none(float(np.median(arr))),
    }


def _scored_pair(render: Path, image: Path, config: EvalConfig, mask: np.ndarray | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The render and its ground truth as ``[3, H, W]`` float32 at the size they are scored at: the image's own,
    or :func:`~twoxplat.cameras.scaled_size` of it (both resized with :func:`resize_area`, never upsampled), and the
    image's keep ``mask`` (stored size, ``[h, w]`` bool) at that size (None without one)."""
    pred, gt = load_image(render), load_image(image)
    (h, w), (ph, pw) = gt.shape[:2], pred.shape[:2]
    if config.resolution is None and config.downscale is None:
        if (ph, pw) != (h, w):
            raise bad_input(render, f"render is {pw}x{ph} but {image.name} is {w}x{h} (score both at one size with "
                            "--resolution or --downscale)")
    else:
        tw, th = scaled_size(w, h, config.resolution, config.downscale)
        if tw > w or th > h:
            raise UsageError(f"--resolution {config.resolution}: larger than {image.name} ({w}x{h}); eval never "
                             "upsamples")
        if abs(pw * h - ph * w) > (w + h) / 2:  # more than the rounding of a scaled size
            raise bad_input(render, f"render is {pw}x{ph}, not the aspect of {image.name} ({w}x{h})")
        if pw < tw or ph < th:
            raise bad_input(render, f"render is {pw}x{ph}, smaller than the {tw}x{th} it is scored at; render it "
                            "larger or score at a lower --resolution")
        pred, gt = resize_area(pred, tw, th), resize_area(gt, tw, th)
        if mask is not None:
            mask = kept(resize_area(mask.astype(np.float32)[..., None], tw, th)[..., 0])
    return (torch.from_numpy(pred).permute(2, 0, 1), torch.from_numpy(gt).permute(2, 0, 1),
            None if mask is None else torch.from_numpy(mask))


def evaluate_images(renders: Path, images: Path, config: EvalConfig, sheet: list | None = None) -> dict[str, Any]:
    """Per-image and aggregate PSNR/SSIM/LPIPS of the renders against the ground truth (matched by name); with
    ``sheet``, also a contact-sheet row per image appended to it (:func:`twoxplat.io.figures.sheet_row`, at the
    scored size; with masks, the masked pixels shown without error)."""
    pairs, unmatched_pred, unmatched_gt = match_images(renders, images)
    # A render without its photo is a mistake; photos without renders are usual (e.g. a run's training views, when
    # only the held-out ones were rendered), so they are listed in the JSON but not announced.
    if unmatched_pred:
        console.warn(f"not evaluated: {len(unmatched_pred)} render(s) {_some(unmatched_pred)} have no ground-truth "
                     f"image of the same name in {images} (listed in the metrics JSON)")
    device = resolve_device(config.device)
    lpips_model, lpips_reason = None, None
    if not config.lpips:
        lpips_reason = "disabled (--no-lpips)"
    else:
        try:
            lpips_model = load_lpips_vgg(config.vgg_weights, config.lpips_weights, device)
        except MissingWeightsError as exc:
            lpips_reason = str(exc)
            console.warn(f"LPIPS is not computed: {lpips_reason}")
    masks = None if config.masks is None else check_folder(config.masks)
    per_image, sizes = [], set()
    with torch.no_grad():
        for pred_name, gt_name in console.track(pairs, "image metrics", unit="images"):
            stored = None if masks is None else load_mask(masks, gt_name, image_size(images / gt_name)[::-1])
            pred, gt, mask = _scored_pair(renders / pred_name, images / gt_name, config, stored)
            sizes.add((gt.shape[2], gt.shape[1]))
            row = {
                "name": gt_name, "render": pred_name,
                "psnr": float(image_metrics.psnr(pred, gt, mask)),
                "ssim": float(image_metrics.ssim(pred, gt, mask=mask)), "lpips": None,
            }
            photo = gt
            if mask is not None:
                row["kept_fraction"] = float(mask.float().mean())
                gt = image_metrics.fill_masked(pred, gt, mask)  # LPIPS sees no difference where masked
            if lpips_model is not None:
                row["lpips"] = float(lpips_model(pred[None].to(device), gt[None].to(device))[0])
            per_image.append(row)
            if sheet is not None:
                sheet.append(figures.sheet_row(gt_name, pred.permute(1, 2, 0).numpy(), photo.permute(1, 2, 0).numpy(),
                                               image_metrics.finite_or_none(row["psnr"]), gt.permute(1, 2, 0).numpy()))
    keys = ("psnr", "ssim") + (("lpips",) if lpips_model is not None else ())
    summary = {k: _stats([r[k] for r in per_image]) for k in keys}
    if lpips_model is None:
        summary["lpips"] = {"mean": None, "std": None, "median": None}
    for row in per_image:
        row["psnr"] = image_metrics.finite_or_none(row["psnr"])
    return {
        "renders": str(renders), "ground_truth": str(images), "count": len(per_image),
        "masked": masks is not None, "masks": None if masks is None else str(masks),
        "resolution": [list(s) for s in sorted(sizes)],
        "scale": None if config.resolution is None and config.downscale is None else {
            "resolution": config.resolution, "downscale": config.downscale, "filter": RESIZE_FILTER},
        "unmatched_renders": unmatched_pred, "unmatched_ground_truth": unmatched_gt,
        "protocol": {
            "psnr": image_metrics.PSNR_PROTOCOL + "; null = identical images (infinite PSNR)",
            "ssim": image_metrics.SSIM_PROTOCOL,
            "lpips": None if lpips_model is None else {
                "net": "vgg", "version": "0.1", "input": "[0,1] scaled to [-1,1]",
                "weights": [p.name for p in lpips_model.weight_files],
            },
            "lpips_unavailable": lpips_reason,
            "std": "population standard deviation over images",
            "resolution": "[width, height] of the evaluated images",
            "scale": "null: the stored size; else the long side or factor both images were resized to first",
            "masks": None if masks is None else {
                "files": KEEP_RULE, **image_metrics.MASKED_PROTOCOL,
                "lpips": "on the images with the masked pixels of the ground truth set to the render's",
                "kept_fraction": "per image: the fraction of kept pixels at the evaluated size",
            },
        },
        "summary": summary,
        "per_image": per_image,
    }


# -------------------------------------------------------------------------------------------------- poses
def _err_stats(values: torch.Tensor) -> dict[str, float]:
    v = values.double()
    return {"mean": float(v.mean()), "median": float(v.median()), "max": float(v.max())}


def evaluate_poses(poses: Path, reference: Path, plot: Path | None = None, overwrite: bool = False) -> dict[str, Any]:
    """Compare a predicted COLMAP model with a reference one over their common image names; with ``plot``, also
    draw the cameras there after the Sim(3) alignment (:func:`twoxplat.io.figures.write_pose_plot`)."""
    pred_all, ref_all = read_poses(poses), read_poses(reference)
    common = sorted(set(pred_all) & set(ref_all))
    if len(common) < 2:
        found = "no image name" if not common else f"only one image name ({common[0]!r})"
        raise bad_input(poses, f"{found} in common with the reference {reference}; pose metrics need at least 2")
    pred_w2c = torch.stack([pred_all[n] for n in common])
    ref_w2c = torch.stack([ref_all[n] for n in common])
    pred_c2w, ref_c2w = invert_se3(pred_w2c), invert_se3(ref_w2c)
    unmatched_pred = sorted(set(pred_all) - set(common))
    unmatched_ref = sorted(set(ref_all) - set(common))
    if unmatched_pred or unmatched_ref:
        console.warn(
            f"not evaluated, no counterpart: {len(unmatched_pred)} predicted view(s) {_some(unmatched_pred)} and "
            f"{len(unmatched_ref)} reference view(s) {_some(unmatched_ref)}"
        )

    v1 = pose_metrics.yonosplat_pose_errors(pred_c2w, ref_c2w, dtype=torch.float64)
    v2 = pose_metrics.relative_pose_errors(pred_c2w, ref_c2w)
    auc_v1 = pose_metrics.auc_trapezoid([float(v1["scene_err"])], pose_metrics.V1_THRESHOLDS)
    auc_v2 = pose_metrics.auc_histogram(v2["pair_err"], pose_metrics.V2_THRESHOLDS)
    try:
        centers = pose_metrics.aligned_center_errors(pred_c2w[:, :3, 3], ref_c2w[:, :3, 3])
        center_reason = None
    except ValueError as exc:
        centers, center_reason = None, str(exc)

    per_view = []
    for k, name in enumerate(common):
        row: dict[str, Any] = {"name": name}
        row["v1_err_R_deg"] = None if k == 0 else float(v1["err_R"][k - 1])
        row["v1_err_t_deg"] = None if k == 0 else float(v1["err_t"][k - 1])
        if centers is not None:
            row["center_error"] = float(centers["errors"][k])
            row["center_error_rel"] = image_metrics.finite_or_none(float(centers["errors_rel"][k]))
        per_view.append(row)

    center_block: dict[str, Any] = {"unavailable": center_reason}
    if centers is not None:
        rel = centers["errors_rel"]
        center_block = {
            "method": "Umeyama Sim(3) least squares of predicted centres onto reference centres",
            **_err_stats(centers["errors"]),
            "mean_rel": image_metrics.finite_or_none(float(rel.mean())),
            "median_rel": image_metrics.finite_or_none(float(rel.median())),
            "reference_extent": float(centers["extent"]),
            "extent_definition": "largest distance between two reference camera centres",
            "alignment": {
                "scale": float(centers["scale"]), "R": centers["R"].tolist(), "t": centers["t"].tolist(),
            },
        }
    if plot is not None and centers is not None:
        R, scale, t = centers["R"], centers["scale"], centers["t"]
        figures.write_pose_plot(
            (scale * (pred_c2w[:, :3, 3].double() @ R.T) + t).numpy(), ref_c2w[:, :3, 3].double().numpy(),
            (pred_c2w[:, :3, 2].double() @ R.T).numpy(), ref_c2w[:, :3, 2].double().numpy(),
            f"{len(common)} cameras after Sim(3) alignment   AUC@5/10/20: V1 "
            + "/".join(f"{a:.3f}" for a in auc_v1) + "  V2 " + "/".join(f"{a:.3f}" for a in auc_v2), plot,
            overwrite=overwrite)
    return {
        "prediction": str(find_model_dir(poses)), "reference": str(find_model_dir(reference)),
        "count": len(common), "unmatched_prediction": unmatched_pred, "unmatched_reference": unmatched_ref,
        "auc_v1_yonosplat": {
            "protocol": pose_metrics.V1_PROTOCOL, "anchor_view": common[0], "scenes": 1,
            "precision": "float64 (the official float32 evaluator differs by up to ~1e-3 deg per view)",
            "scene_error_deg": float(v1["scene_err"]),
            **{f"auc@{t}": a for t, a in zip(pose_metrics.V1_THRESHOLDS, auc_v1)},
        },
        "auc_v2_vggt": {
            "protocol": pose_metrics.V2_PROTOCOL, "pairs": int(v2["pair_err"].numel()), "precision": "float64",
            **{f"auc@{t}": a for t, a in zip(pose_metrics.V2_THRESHOLDS, auc_v2)},
        },
        "relative_rotation_error_deg": _err_stats(v2["rot_err"]),
        "relative_translation_error_deg": _err_stats(v2["trans_err"]),
        "center_error": center_block,
        "per_view": per_view,
    }


# --------------------------------------------------------------------------------------------------- main
def _versions() -> dict[str, str]:
    return {
        "twoxplat": __version__, "python": platform.python_version(), "torch": torch.__version__,
        "numpy": np.__version__, "pycolmap": pycolmap.__version__,
    }


def main(
    renders: Path | None = None,
    images: Path | None = None,
    poses: Path | None = None,
    reference: Path | None = None,
    output: Path | None = None,
    config: EvalConfig | None = None,
) -> dict[str, Any]:
    """Evaluate renders against images and/or a pose model against a reference; write ``output`` (JSON) if given,
    with its figures beside it (:func:`figure_paths`, named in the JSON's ``figures``) unless ``figures`` is off.

    Raises :class:`UsageError` when neither pair (or only half of one) is given, :class:`BadInputError` for
    missing or unmatched inputs, :class:`OutputExistsError` when ``output`` exists without ``overwrite``.
    Nothing is written when an error is raised.
    """
    config = config or EvalConfig()
    check_scale(config.resolution, config.downscale, upscale=False)
    if (renders is None) != (images is None):
        raise UsageError("--renders and --images go together (renders are compared with ground-truth images)")
    if (poses is None) != (reference is None):
        raise UsageError("--poses and --reference go together (a predicted model is compared with a reference)")
    if renders is None and poses is None:
        raise UsageError("nothing to evaluate: give --renders DIR --images DIR and/or --poses MODEL --reference MODEL")
    drawn = {}
    if output is not None:
        # Every image of the two folders may be read: -o naming one of them must not replace it.
        files = [Path(folder) / n for folder in (renders, images) if folder is not None for n in list_images(folder)]
        inputs = [renders, images, poses, reference, config.masks, *files]
        check_writable(output, config.overwrite, inputs=inputs)
        if config.figures:
            wanted = {"contact_sheet": renders is not None, "pose_plot": poses is not None}
            drawn = {k: path for k, path in figure_paths(output).items() if wanted[k]}
            for path in drawn.values():
                check_writable(path, config.overwrite, inputs=inputs)
    metrics: dict[str, Any] = {"seed": config.seed, "versions": _versions(), "timings": {}}
    rows = [] if "contact_sheet" in drawn else None
    if renders is not None:
        with console.stage("image metrics") as timing:
            metrics["images"] = evaluate_images(Path(renders), Path(images), config, rows)
        metrics["timings"]["images_s"] = timing["seconds"]
    if poses is not None:
        with console.stage("pose metrics") as timing:
            metrics["poses"] = evaluate_poses(Path(poses), Path(reference), drawn.get("pose_plot"), config.overwrite)
        metrics["timings"]["poses_s"] = timing["seconds"]
    if rows:  # drawn once every metric is computed: a failure leaves no figure behind
        figures.write_contact_sheet(rows, drawn["contact_sheet"], overwrite=config.overwrite)
    made = {"contact_sheet": bool(rows),  # none without images, or without a Sim(3) alignment of the cameras
            "pose_plot": poses is not None and "unavailable" not in metrics["poses"]["center_error"]}
    drawn = {k: path for k, path in drawn.items() if made[k]}
    if drawn:
        metrics["figures"] = {k: path.name for k, path in drawn.items()}
        console.log("drew " + ", ".join(str(path) for path in drawn.values()))
    if output is not None:
        with atomic_path(output, overwrite=config.overwrite) as tmp:
            tmp.write_text(json.dumps(metrics, indent=2, allow_nan=False) + "\n")
        console.log(f"wrote {output}")
    return metrics

