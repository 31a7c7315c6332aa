"""Camera conventions: the one place where poses, quaternions, intrinsics and scene frames are converted.

Conventions used everywhere in 2xplat (REFERENCE.md §2):

* ``w2c`` is world-to-camera ``[..., 4, 4]`` with OpenCV axes (x right, y down, z forward); it equals COLMAP
  ``cam_from_world`` and gsplat ``viewmats``. ``c2w`` is its inverse; the camera centre is ``c2w[..., :3, 3]``.
* Pixel centres sit at ``(u + 0.5, v + 0.5)``, with the origin at the top-left corner of the image (COLMAP).
* ``K`` is ``[..., 3, 3]`` in pixels; ``fxfycxcy`` is ``[..., 4]`` in pixels.
* Quaternions: ``wxyz`` (COLMAP text/binary, gsplat, INRIA PLY) unless a function says ``xyzw`` (pycolmap,
  DA3 pose encoding, scipy).

All functions take and return torch tensors and work batched over leading dimensions.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

# OpenGL/Blender camera axes (x right, y up, z back) -> OpenCV: flip y and z.
OPENGL_TO_OPENCV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))


# --------------------------------------------------------------------------------------------- rigid motions
def invert_se3(T: Tensor) -> Tensor:
    """Analytic inverse of rigid transforms ``[..., 4, 4]`` (or ``[..., 3, 4]``): ``[R | t] -> [Rᵀ | -Rᵀt]``.

    Returns ``[..., 4, 4]``. This is the inverse the official ray map, PRoPE and camera losses use.
    """
    R = T[..., :3, :3]
    t = T[..., :3, 3:4]
    Rt = R.transpose(-1, -2)
    out = torch.zeros(T.shape[:-2] + (4, 4), dtype=T.dtype, device=T.device)
    out[..., :3, :3] = Rt
    out[..., :3, 3:4] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def to_homogeneous(T: Tensor) -> Tensor:
    """``[..., 3, 4]`` -> ``[..., 4, 4]`` with a ``[0, 0, 0, 1]`` last row (4x4 inputs pass through)."""
    if T.shape[-2] == 4:
        return T
    bottom = torch.zeros(T.shape[:-2] + (1, 4), dtype=T.dtype, device=T.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([T, bottom], dim=-2)


def camera_centers(w2c: Tensor) -> Tensor:
    """Camera centres ``[..., 3]`` from world-to-camera ``[..., 4, 4]``: ``C = -Rᵀt``."""
    R = w2c[..., :3, :3]
    t = w2c[..., :3, 3:4]
    return -(R.transpose(-1, -2) @ t)[..., 0]


def opengl_to_opencv_c2w(c2w_gl: Tensor) -> Tensor:
    """NeRF/Blender/instant-ngp/nerfstudio c2w (OpenGL axes) -> OpenCV c2w. The inverse map is the same."""
    return c2w_gl @ OPENGL_TO_OPENCV.to(c2w_gl)


def llff_to_opencv_c2w(poses_3x4: Tensor) -> Tensor:
    """LLFF ``poses_bounds`` rotation columns ``[down, right, back]`` -> OpenCV c2w ``[..., 4, 4]``."""
    R = poses_3x4[..., :3, :3]
    R_cv = torch.stack([R[..., 1], R[..., 0], -R[..., 2]], dim=-1)
    return to_homogeneous(torch.cat([R_cv, poses_3x4[..., :3, 3:4]], dim=-1))


def opencv_to_llff_c2w(c2w: Tensor) -> Tensor:
    """OpenCV c2w -> LLFF ``[down, right, back | centre]`` ``[..., 3, 4]`` (inverse of :func:`llff_to_opencv_c2w`)."""
    R = c2w[..., :3, :3]
    R_llff = torch.stack([R[..., 1], R[..., 0], -R[..., 2]], dim=-1)
    return torch.cat([R_llff, c2w[..., :3, 3:4]], dim=-1)


def look_at_c2w(eye: Tensor, target: Tensor, up: Tensor) -> Tensor:
    """OpenCV c2w ``[..., 4, 4]`` of cameras at ``eye`` ``[..., 3]`` looking at ``target`` ``[..., 3]``.

    ``up`` ``[..., 3]`` is the world's up direction; the image's y axis (down) points against it.
    Columns: right = fwd × up, down = fwd × right, fwd = normalise(target - eye).
    """
    fwd = torch.nn.functional.normalize(target - eye, dim=-1)
    right = torch.nn.functional.normalize(torch.cross(fwd, up.expand_as(fwd), dim=-1), dim=-1)
    down = torch.cross(fwd, right, dim=-1)
    R = torch.stack([right, down, fwd], dim=-1)
    return to_homogeneous(torch.cat([R, eye[..., None]], dim=-1))


# ------------------------------------------------------------------------------------------ Lie algebra
def skew(v: Tensor) -> Tensor:
    """Cross-product matrices ``[..., 3, 3]`` of ``v`` ``[..., 3]``: ``skew(v) @ x == v × x``."""
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(v.shape[:-1] + (3, 3))


def se3_exp(tau: Tensor) -> Tensor:
    """Exponential map ``[..., 6] -> [..., 4, 4]`` of twists ``tau = [rho (translation), theta (rotation)]``.

    ``R = exp(skew(theta))`` (Rodrigues) and ``t = V·rho`` with ``V = I + B·skew(theta) + C·skew(theta)²``,
    ``B = (1 - cos θ)/θ²``, ``C = (θ - sin θ)/θ³``. Small angles use Taylor series, so the map and its gradient
    are finite at ``tau = 0`` (where the Jacobian is the identity): left-perturbation pose updates
    ``w2c <- se3_exp(tau) @ w2c`` (NoPoSplat/YoNoSplat EPA) differentiate at zero.
    """
    rho, theta = tau[..., :3], tau[..., 3:]
    t2 = (theta * theta).sum(-1)[..., None, None]
    small = t2 < 1e-6
    safe = torch.where(small, torch.ones_like(t2), t2)
    th = safe.sqrt()
    A = torch.where(small, 1 - t2 / 6 + t2 * t2 / 120, torch.sin(th) / th)
    B = torch.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - torch.cos(th)) / safe)
    C = torch.where(small, 1 / 6 - t2 / 120 + t2 * t2 / 5040, (th - torch.sin(th)) / (safe * th))
    W = skew(theta)
    W2 = W @ W
    eye = torch.eye(3, dtype=tau.dtype, device=tau.device).expand_as(W)
    R = eye + A * W + B * W2
    V = eye + B * W + C * W2
    T = torch.zeros(tau.shape[:-1] + (4, 4), dtype=tau.dtype, device=tau.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = (V @ rho[..., None])[..., 0]
    T[..., 3, 3] = 1.0
    return T


# ----------------------------------------------------------------------------------------------- quaternions
def wxyz_to_xyzw(q: Tensor) -> Tensor:
    return torch.cat([q[..., 1:], q[..., :1]], dim=-1)


def xyzw_to_wxyz(q: Tensor) -> Tensor:
    return torch.cat([q[..., 3:], q[..., :3]], dim=-1)


def quat_wxyz_to_rotmat(q: Tensor) -> Tensor:
    """Rotation matrices ``[..., 3, 3]`` from (not necessarily unit) Hamilton quaternions ``[..., 4]`` wxyz.

    Uses the ``2/|q|²`` factor, so ``q`` and ``λq`` give the same rotation (as DA3 and gsplat do).
    """
    w, x, y, z = q.unbind(-1)
    s = 2.0 / (q * q).sum(-1)
    R = torch.stack(
        [
            1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w),
            s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w),
            s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y),
        ],
        dim=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def quat_xyzw_to_rotmat(q: Tensor) -> Tensor:
    """Like :func:`quat_wxyz_to_rotmat` for xyzw quaternions (DA3 pose encoding, pycolmap)."""
    return quat_wxyz_to_rotmat(xyzw_to_wxyz(q))


def rotmat_to_quat_xyzw(m: Tensor) -> Tensor:
    """Unit quaternions ``[..., 4]`` xyzw with ``w >= 0`` from rotation matrices ``[..., 3, 3]``.

    The four-candidate construction of DA3's pose encoding (REFERENCE.md §3.1.4), kept operation for operation
    so that encodings agree bitwise with the official code.
    """
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    q_abs = torch.sqrt(
        torch.clamp(
            torch.stack(
                [
                    1.0 + m00 + m11 + m22,
                    1.0 + m00 - m11 - m22,
                    1.0 - m00 + m11 - m22,
                    1.0 - m00 - m11 + m22,
                ],
                dim=-1,
            ),
            min=0.0,
        )
    )
    candidates_wxyz = torch.stack(
        [
            torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], dim=-1),
        ],
        dim=-2,
    )
    floor = torch.tensor(0.1, dtype=q_abs.dtype, device=q_abs.device)
    candidates_wxyz = candidates_wxyz / (2.0 * q_abs[..., None].max(floor))
    best = q_abs.argmax(dim=-1)
    onehot = torch.nn.functional.one_hot(best, num_classes=4) > 0.5
    q_wxyz = candidates_wxyz[onehot, :].reshape(best.shape + (4,))
    q_xyzw = wxyz_to_xyzw(q_wxyz)
    return torch.where(q_xyzw[..., 3:4] < 0, -q_xyzw, q_xyzw)


def rotmat_to_quat_wxyz(m: Tensor) -> Tensor:
    """Unit quaternions ``[..., 4]`` wxyz (``w >= 0``) from rotation matrices ``[..., 3, 3]``."""
    return xyzw_to_wxyz(rotmat_to_quat_xyzw(m))


def rotation_angle(R: Tensor) -> Tensor:
    """Geodesic angle in radians ``[...]`` of rotations ``[..., 3, 3]``."""
    cos = (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    return torch.arccos(cos.clamp(-1.0, 1.0))


# ------------------------------------------------------------------------------------------------ intrinsics
def intrinsics_matrix(fxfycxcy: Tensor) -> Tensor:
    """``[..., 4]`` (fx, fy, cx, cy) in pixels -> ``K`` ``[..., 3, 3]``."""
    fx, fy, cx, cy = fxfycxcy.unbind(-1)
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    K = torch.stack([fx, zero, cx, zero, fy, cy, zero, zero, one], dim=-1)
    return K.reshape(fxfycxcy.shape[:-1] + (3, 3))


def intrinsics_vector(K: Tensor) -> Tensor:
    """``K`` ``[..., 3, 3]`` -> ``[..., 4]`` (fx, fy, cx, cy)."""
    return torch.stack([K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]], dim=-1)


def scale_intrinsics(K: Tensor, sx: float, sy: float) -> Tensor:
    """Intrinsics of an image resized by ``sx`` horizontally and ``sy`` vertically (corner-origin pixels)."""
    S = torch.diag(torch.tensor([sx, sy, 1.0], dtype=K.dtype, device=K.device))
    return S @ K


def project_points(points: Tensor, w2c: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Pixel coordinates ``[N, 2]`` (corner origin, pixel centres at ``+0.5``) and camera z ``[N]`` of the world
    ``points`` ``[N, 3]`` in one pinhole view: ``w2c`` ``[4, 4]`` OpenCV axes, ``K`` ``[3, 3]``. Points at or behind
    the camera get finite pixels that mean nothing: test ``z > 0``."""
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    return cam[:, :2] / z.clamp_min(1e-9)[:, None] * K[[0, 1], [0, 1]] + K[:2, 2], z


def scaled_size(width: int, height: int, resolution: int | None = None, downscale: float | None = None
                ) -> tuple[int, int]:
    """``(width, height)`` of an image shown with ``resolution`` px on its long side, or with each side divided by
    ``downscale`` (aspect kept; sides rounded, at least 1 px); the size itself when neither is given."""
    if resolution is not None and downscale is not None:
        raise ValueError("give resolution or downscale, not both")
    if resolution is None and downscale is None:
        return int(width), int(height)
    s = resolution / max(width, height) if resolution is not None else 1.0 / downscale
    return max(1, round(width * s)), max(1, round(height * s))


def normalize_intrinsics_prope(K: Tensor, width: int, height: int) -> Tensor:
    """PRoPE/MVP normalised intrinsics: image plane in ``[-1/2, 1/2]²`` over the full image.

    ``[[fx/W, 0, cx/W - 1/2], [0, fy/H, cy/H - 1/2], [0, 0, 1]]``, shape ``[..., 3, 3]``.
    """
    Kn = K.clone()
    Kn[..., 0, 0] = K[..., 0, 0] / width
    Kn[..., 0, 2] = K[..., 0, 2] / width - 0.5
    Kn[..., 1, 1] = K[..., 1, 1] / height
    Kn[..., 1, 2] = K[..., 1, 2] / height - 0.5
    return Kn


# ------------------------------------------------------------------------------------------------------ rays
def pixel_rays(c2w: Tensor, K: Tensor, height: int, width: int) -> tuple[Tensor, Tensor]:
    """Per-pixel rays through pixel centres ``(u + 0.5, v + 0.5)``.

    Args:
        c2w: ``[..., 4, 4]`` camera-to-world, OpenCV axes.
        K: ``[..., 3, 3]`` intrinsics in pixels.
    Returns:
        origins ``[..., H, W, 3]`` (the camera centre) and unit directions ``[..., H, W, 3]`` in world space.
    """
    dtype, device = c2w.dtype, c2w.device
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    fx, fy = K[..., 0, 0, None, None], K[..., 1, 1, None, None]
    cx, cy = K[..., 0, 2, None, None], K[..., 1, 2, None, None]
    x = (u + 0.5 - cx) / fx
    y = (v + 0.5 - cy) / fy
    d_cam = torch.stack([x, y, torch.ones_like(x)], dim=-1)
    d_world = (c2w[..., None, None, :3, :3] @ d_cam[..., None])[..., 0]
    d_world = torch.nn.functional.normalize(d_world, dim=-1)
    origins = c2w[..., None, None, :3, 3].expand_as(d_world)
    return origins, d_world


# ------------------------------------------------------------------------------------- scene normalisation
@dataclass
class SceneNormalization:
    """The 2Xplat scene normalisation ``c2w' = S · A⁻¹ · c2w`` with S scaling translations by ``scale``.

    ``frame`` is the average input camera A ``[..., 4, 4]``; ``scale`` ``[...]`` is the multiplier
    ``1/(scene_scale · max |t|)``. :meth:`apply` maps c2w into the normalised frame and :meth:`invert` maps
    them back; :meth:`points_to_world` maps normalised-frame points (e.g. Gaussian means) back.
    """

    frame: Tensor
    scale: Tensor

    def apply(self, c2w: Tensor) -> Tensor:
        """``[..., N, 4, 4]`` world c2w -> normalised c2w."""
        out = torch.linalg.inv(self.frame)[..., None, :, :] @ c2w
        out = out.clone()
        out[..., :3, 3] = out[..., :3, 3] * self.scale[..., None, None]
        return out

    def invert(self, c2w_norm: Tensor) -> Tensor:
        """``[..., N, 4, 4]`` normalised c2w -> world c2w."""
        out = c2w_norm.clone()
        out[..., :3, 3] = out[..., :3, 3] / self.scale[..., None, None]
        return self.frame[..., None, :, :] @ out

    def points_to_world(self, points: Tensor) -> Tensor:
        """``[..., N, 3]`` normalised-frame points -> world points."""
        p = points / self.scale[..., None, None]
        R = self.frame[..., None, :3, :3]
        return (R @ p[..., None])[..., 0] + self.frame[..., None, :3, 3]

    @property
    def rotation(self) -> Tensor:
        """``[..., 3, 3]`` rotation from the normalised frame to the world frame."""
        return self.frame[..., :3, :3]


def average_camera_frame(c2w: Tensor) -> Tensor:
    """Average camera ``A = [right, down, fwd, mean centre]`` ``[..., 4, 4]`` of ``c2w`` ``[..., N, 4, 4]``.

    fwd = normalise(mean z-axis); down = Gram-Schmidt of the mean y-axis against fwd; right = down × fwd.
    """
    pos = c2w[..., :3, 3].mean(-2)
    fwd = torch.nn.functional.normalize(c2w[..., :3, 2].mean(-2), dim=-1)
    down = c2w[..., :3, 1].mean(-2)
    down = torch.nn.functional.normalize(down - (down * fwd).sum(-1, keepdim=True) * fwd, dim=-1)
    right = torch.cross(down, fwd, dim=-1)
    A = torch.zeros(c2w.shape[:-3] + (4, 4), dtype=c2w.dtype, device=c2w.device)
    A[..., :3, 0] = right
    A[..., :3, 1] = down
    A[..., :3, 2] = fwd
    A[..., :3, 3] = pos
    A[..., 3, 3] = 1.0
    return A


def scene_normalization(input_c2w: Tensor, scene_scale: float = 1.0) -> SceneNormalization:
    """The 2Xplat normalisation defined by the input (context) cameras ``[..., V, 4, 4]`` alone.

    Translations are divided by ``scene_scale`` times the largest absolute *component* over the input views
    after re-framing (the official code; the paper's wording says "maximum translation magnitude").
    """
    frame = average_camera_frame(input_c2w)
    t = (torch.linalg.inv(frame)[..., None, :, :] @ input_c2w)[..., :3, 3]
    scale = 1.0 / (scene_scale * t.abs().amax(dim=(-2, -1)))
    return SceneNormalization(frame=frame, scale=scale)


def first_camera_normalization(input_c2w: Tensor) -> SceneNormalization:
    """YoNoSplat's ``max_pairwise_d`` normalisation: the frame of input view 0, translations divided by the
    largest distance between two input camera centres (``input_c2w`` ``[..., V, 4, 4]``, V >= 2)."""
    centers = input_c2w[..., :3, 3]
    scale = 1.0 / torch.cdist(centers, centers).amax(dim=(-2, -1))
    return SceneNormalization(frame=input_c2w[..., 0, :, :], scale=scale)


def normalize_scene(
    input_c2w: Tensor, target_c2w: Tensor | None = None, scene_scale: float = 1.0
) -> tuple[Tensor, Tensor | None, SceneNormalization]:
    """Normalise input (and optional target) cameras with the frame and scale of the inputs.

    Returns ``(input_c2w_norm, target_c2w_norm or None, normalization)``.
    """
    norm = scene_normalization(input_c2w, scene_scale)
    targets = None if target_c2w is None else norm.apply(target_c2w)
    return norm.apply(input_c2w), targets, norm


# ----------------------------------------------------------------------------------------- camera sets
@dataclass
class Cameras:
    """A set of named pinhole views, the in-memory form of a COLMAP model's cameras and images.

    Attributes:
        names: image names exactly as in the COLMAP model (relative to the image folder).
        w2c: ``[N, 4, 4]`` float64 world-to-camera, OpenCV axes (COLMAP ``cam_from_world``).
        K: ``[N, 3, 3]`` float64 intrinsics in pixels at ``width × height``, corner-origin pixels.
        width, height: ``[N]`` int64 image sizes.
    """

    names: list[str]
    w2c: Tensor
    K: Tensor
    width: Tensor
    height: Tensor

    def __post_init__(self) -> None:
        n = len(self.names)
        if self.w2c.shape != (n, 4, 4) or self.K.shape != (n, 3, 3):
            raise ValueError(f"Cameras: {n} names but w2c {tuple(self.w2c.shape)} and K {tuple(self.K.shape)}")
        if self.width.shape != (n,) or self.height.shape != (n,):
            raise ValueError("Cameras: width and height must have one entry per name")

    def __len__(self) -> int:
        return len(self.names)

    @property
    def c2w(self) -> Tensor:
        return invert_se3(self.w2c)

    @property
    def centers(self) -> Tensor:
        return camera_centers(self.w2c)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def select(self, indices: list[int] | Tensor) -> "Cameras":
        idx = torch.as_tensor(indices, dtype=torch.long)
        return Cameras(
            names=[self.names[i] for i in idx.tolist()], w2c=self.w2c[idx], K=self.K[idx],
            width=self.width[idx], height=self.height[idx],
        )

    def select_names(self, names: list[str]) -> "Cameras":
        return self.select([self.index(n) for n in names])

    def scaled(self, resolution: int | None = None, downscale: float | None = None) -> "Cameras":
        """The same views at another image size (:func:`scaled_size` per camera): K scaled by new/old size on
        each axis (corner-origin pixels, so the pixel grid maps exactly), poses unchanged."""
        sizes = [scaled_size(int(w), int(h), resolution, downscale) for w, h in zip(self.width, self.height)]
        width = torch.tensor([s[0] for s in sizes], dtype=self.width.dtype)
        height = torch.tensor([s[1] for s in sizes], dtype=self.height.dtype)
        K = torch.stack([scale_intrinsics(k, float(w1 / w0), float(h1 / h0)) for k, w0, h0, w1, h1
                         in zip(self.K, self.width, self.height, width, height)]) if len(self) else self.K.clone()
        return Cameras(names=list(self.names), w2c=self.w2c, K=K, width=width, height=height)
