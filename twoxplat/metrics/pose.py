"""Pose metrics: relative-pose errors, the two pose-AUC protocols, and Sim(3)-aligned camera-centre errors.

REFERENCE.md §7.4. Both AUC protocols use scale-invariant errors, so predicted and reference cameras may live
in different world frames and scales:

* **V1, YoNoSplat / NoPoSplat** (the one the 2Xplat paper compares with): per scene, both pose sets are anchored
  to their view 0 (``T_i <- T_0⁻¹ T_i``, c2w); view i = 1..V-1 is compared with reference view i; the view
  error is ``max(e_t, e_R)``; the scene error is the mean over views; AUC@T is the trapezoid area under the
  recall curve of the scene errors, held flat up to T.
* **V2, VGGT / PoseDiffusion**: all pairs i < j, relative pose ``w2c_i · w2c_j⁻¹``; the pair error is
  ``max(e_R, e_t)``; AUC@T is the mean of the cumulative 1° histogram of the pooled pair errors.

Poses are ``[..., V, 4, 4]`` camera-to-world (c2w) with OpenCV axes unless a function says otherwise.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from twoxplat.cameras import rotmat_to_quat_wxyz

V1_THRESHOLDS = (5, 10, 20)
V2_THRESHOLDS = (5, 10, 20)
V1_PROTOCOL = (
    "V1 YoNoSplat/NoPoSplat: both pose sets anchored to view 0 (c2w, T_i <- inv(T_0) T_i); views 1..V-1 vs "
    "reference view i; e = max(e_t folded to min(e, 180-e), e_R); scene error = mean over views; AUC = trapezoid "
    "area of the recall curve over scenes, held flat up to the threshold, divided by it"
)
V2_PROTOCOL = (
    "V2 VGGT/PoseDiffusion: all pairs i<j, rel = w2c_i inv(w2c_j); e_R from the relative quaternions, e_t = angle "
    "between relative translations (180-deg folded); e = max(e_R, e_t) per pair; AUC = mean of the cumulative "
    "1-degree histogram divided by the number of pairs"
)


# ----------------------------------------------------------------------------------- V1 (YoNoSplat) errors
def anchor_to_first_view(c2w: Tensor) -> Tensor:
    """``[..., V, 4, 4]`` c2w -> the same cameras in view 0's frame, ``inv(T_0) @ T_i`` (general inverse)."""
    return torch.linalg.inv(c2w[..., :1, :, :]) @ c2w


def _yonosplat_view_error(pred: Tensor, gt: Tensor) -> tuple[Tensor, Tensor]:
    """One view, one pose at a time, as the official evaluator: 1-D dot and plain 3x3 product."""
    t, t_gt = pred[:3, 3], gt[:3, 3]
    cos_t = torch.dot(t, t_gt) / (torch.linalg.norm(t) * torch.linalg.norm(t_gt))
    e_t = torch.rad2deg(torch.acos(torch.clamp(cos_t, -1.0, 1.0)))
    e_t = torch.minimum(e_t, 180.0 - e_t)
    cos_R = (torch.trace(pred[:3, :3].T @ gt[:3, :3]) - 1.0) / 2.0
    e_R = torch.rad2deg(torch.acos(torch.clamp(cos_R, -1.0, 1.0)))
    return e_t, e_R


def yonosplat_pose_errors(
    pred_c2w: Tensor, gt_c2w: Tensor, dtype: torch.dtype = torch.float32
) -> dict[str, Tensor]:
    """V1 errors of scenes ``[S, V, 4, 4]`` (or one scene ``[V, 4, 4]``) of c2w poses, in ``dtype``.

    ``float32`` (default) follows the official evaluator step for step (one view at a time) and reproduces its
    bits; ``float64`` is the more accurate measurement (the two differ by up to ~1e-3° per view).

    Returns ``pred_anchored``/``gt_anchored`` ``[S, V, 4, 4]``, ``err_t``/``err_R``/``err_pose`` ``[S, V-1]``
    in degrees, and ``scene_err`` ``[S]`` (mean of ``err_pose`` over views, in ``dtype``).
    """
    single = pred_c2w.dim() == 3
    pred = anchor_to_first_view(pred_c2w.to(dtype).reshape(-1, *pred_c2w.shape[-3:]))
    gt = anchor_to_first_view(gt_c2w.to(dtype).reshape(-1, *gt_c2w.shape[-3:]))
    if pred.shape != gt.shape or pred.shape[1] < 2:
        raise ValueError(f"need matching pose sets of >= 2 views, got {tuple(pred.shape)} and {tuple(gt.shape)}")
    S, V = pred.shape[:2]
    err_t = torch.empty(S, V - 1, dtype=dtype)
    err_R = torch.empty(S, V - 1, dtype=dtype)
    for s in range(S):
        for i in range(1, V):
            err_t[s, i - 1], err_R[s, i - 1] = _yonosplat_view_error(pred[s, i], gt[s, i])
    err_pose = torch.maximum(err_t, err_R)
    out = {
        "pred_anchored": pred, "gt_anchored": gt, "err_t": err_t, "err_R": err_R, "err_pose": err_pose,
        "scene_err": err_pose.mean(dim=-1),
    }
    if single:
        out = {k: v[0] for k, v in out.items()}
    return out


def auc_trapezoid(
    errors: Sequence[float] | np.ndarray | Tensor, thresholds: Sequence[float] = V1_THRESHOLDS
) -> list[float]:
    """V1 AUC@T for each threshold (float64): trapezoid rule under the recall curve of ``errors`` (degrees).

    The curve starts at (0, 0), steps up by 1/n at each sorted error, and is held flat from the last error
    below T out to T; the area is divided by T.
    """
    err = np.sort(np.asarray(errors, dtype=np.float64).ravel())
    if err.size == 0:
        raise ValueError("auc_trapezoid: no errors")
    recall = np.arange(1, err.size + 1, dtype=np.float64) / err.size
    err = np.concatenate([[0.0], err])
    recall = np.concatenate([[0.0], recall])
    aucs = []
    for t in thresholds:
        last = int(np.searchsorted(err, t))
        x = np.concatenate([err[:last], [t]])
        y = np.concatenate([recall[:last], [recall[last - 1]]])
        aucs.append(float(np.trapezoid(y, x=x) / t))
    return aucs


# -------------------------------------------------------------------------------------- V2 (VGGT) errors
def pair_indices(num_views: int) -> tuple[Tensor, Tensor]:
    """All pairs i < j in ``torch.combinations`` order: (0,1), (0,2), ..., (V-2, V-1). Two ``[P]`` int64."""
    pairs = torch.combinations(torch.arange(num_views), r=2)
    return pairs[:, 0], pairs[:, 1]


def _quat_angle_deg(q_pred: Tensor, q_gt: Tensor) -> Tensor:
    dot2 = (q_pred * q_gt).sum(-1).square()
    return torch.rad2deg(torch.arccos(1.0 - 2.0 * (1.0 - dot2).clamp_min(1e-15)))


def _direction_angle_deg(t_pred: Tensor, t_gt: Tensor) -> Tensor:
    a = t_pred / (t_pred.norm(dim=-1, keepdim=True) + 1e-15)
    b = t_gt / (t_gt.norm(dim=-1, keepdim=True) + 1e-15)
    dot2 = (a * b).sum(-1).square()
    return torch.rad2deg(torch.arccos(torch.sqrt(1.0 - (1.0 - dot2).clamp_min(1e-15))))


def relative_pose_errors(pred_c2w: Tensor, gt_c2w: Tensor) -> dict[str, Tensor]:
    """V2 errors of every pair i < j of ``[..., V, 4, 4]`` c2w, float64.

    Returns ``rot_err``/``trans_err``/``pair_err`` ``[..., P]`` in degrees and ``pair_i``/``pair_j`` ``[P]``.
    ``trans_err`` is in ``[0, 90]`` (the squared cosine folds the sign).
    """
    pred_w2c = torch.linalg.inv(pred_c2w.double())
    gt_w2c = torch.linalg.inv(gt_c2w.double())
    i, j = pair_indices(pred_c2w.shape[-3])
    rel_pred = pred_w2c[..., i, :, :] @ torch.linalg.inv(pred_w2c[..., j, :, :])
    rel_gt = gt_w2c[..., i, :, :] @ torch.linalg.inv(gt_w2c[..., j, :, :])
    rot = _quat_angle_deg(rotmat_to_quat_wxyz(rel_pred[..., :3, :3]), rotmat_to_quat_wxyz(rel_gt[..., :3, :3]))
    trans = _direction_angle_deg(rel_pred[..., :3, 3], rel_gt[..., :3, 3])
    return {"rot_err": rot, "trans_err": trans, "pair_err": torch.maximum(rot, trans), "pair_i": i, "pair_j": j}


def auc_histogram(
    errors: Sequence[float] | np.ndarray | Tensor, thresholds: Sequence[int] = V2_THRESHOLDS
) -> list[float]:
    """V2 AUC@T (float64): mean over 1° bins up to T of the cumulative fraction of ``errors`` (degrees) per bin."""
    err = np.asarray(errors, dtype=np.float64).ravel()
    if err.size == 0:
        raise ValueError("auc_histogram: no errors")
    aucs = []
    for t in thresholds:
        hist, _ = np.histogram(err, bins=np.arange(int(t) + 1))
        aucs.append(float(np.mean(np.cumsum(hist / err.size))))
    return aucs


# --------------------------------------------------------------------------------- Sim(3) camera centres
def umeyama_sim3(src: Tensor, dst: Tensor, with_scale: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """Least-squares similarity ``dst ≈ s · R @ src + t`` (Umeyama 1991) between point sets ``[N, 3]``.

    Returns ``(s [], R [3, 3], t [3])`` in float64, with ``det(R) = +1``. Needs N >= 2 points of ``src`` that
    are not all equal; with N = 2 (or collinear points) the rotation about their line is arbitrary.
    """
    src, dst = src.double(), dst.double()
    if src.shape != dst.shape or src.dim() != 2 or src.shape[1] != 3 or src.shape[0] < 2:
        raise ValueError(f"umeyama_sim3: need two [N>=2, 3] point sets, got {tuple(src.shape)}, {tuple(dst.shape)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = xs.square().sum(-1).mean()
    if var_s <= 0:
        raise ValueError("umeyama_sim3: all source points coincide")
    cov = xd.T @ xs / src.shape[0]
    U, D, Vh = torch.linalg.svd(cov)
    sign = torch.ones(3, dtype=src.dtype)
    if torch.det(U) * torch.det(Vh) < 0:
        sign[2] = -1.0
    R = U @ torch.diag(sign) @ Vh
    s = (D * sign).sum() / var_s if with_scale else torch.ones((), dtype=src.dtype)
    t = mu_d - s * (R @ mu_s)
    return s, R, t


def max_pairwise_distance(points: Tensor) -> Tensor:
    """Largest distance between two of the points ``[N, 3]`` (0 for a single point)."""
    return torch.cdist(points.double()[None], points.double()[None])[0].max()


def aligned_center_errors(pred_centers: Tensor, ref_centers: Tensor) -> dict[str, Tensor]:
    """Camera-centre errors ``[N]`` after the Sim(3) alignment of the predicted centres onto the reference.

    Returns ``errors`` (reference units), ``errors_rel`` (divided by the reference extent, the largest distance
    between two reference centres), ``extent``, and the alignment ``scale``, ``R``, ``t``.
    """
    s, R, t = umeyama_sim3(pred_centers, ref_centers)
    aligned = s * (pred_centers.double() @ R.T) + t
    errors = (aligned - ref_centers.double()).norm(dim=-1)
    extent = max_pairwise_distance(ref_centers)
    rel = errors / extent if extent > 0 else torch.full_like(errors, math.nan)
    return {"errors": errors, "errors_rel": rel, "extent": extent, "scale": s, "R": R, "t": t}

