"""EWA projection kernels (forward with in-kernel radii, and the hand-written backward)."""

from __future__ import annotations

import math

import numpy as np

from twoxplat.render.backends.cpu.common import CHUNKS, FASTMATH, chunk_range
from twoxplat.render.backends.cpu.jit import njit, prange
from twoxplat.render.projection import ALPHA_THRESHOLD, MAX_EXTEND

# The same maths as :func:`twoxplat.render.projection.project_gaussians` (float64, one (view, Gaussian) pair at a
# time) with a hand-written backward pass: torch autograd of the elementwise version costs ~50 ms at 50k Gaussians.


@njit(inline="always")
def _rotation(quats, n, R):
    """Unit-normalised wxyz quaternion ``n`` -> rotation R (in place); returns the normalised q and 1/|q|."""
    qw, qx, qy, qz = np.float64(quats[n, 0]), np.float64(quats[n, 1]), np.float64(quats[n, 2]), np.float64(quats[n, 3])
    inv = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw * inv, qx * inv, qy * inv, qz * inv
    R[0, 0] = 1 - 2 * (qy * qy + qz * qz)
    R[0, 1] = 2 * (qx * qy - qw * qz)
    R[0, 2] = 2 * (qx * qz + qw * qy)
    R[1, 0] = 2 * (qx * qy + qw * qz)
    R[1, 1] = 1 - 2 * (qx * qx + qz * qz)
    R[1, 2] = 2 * (qy * qz - qw * qx)
    R[2, 0] = 2 * (qx * qz - qw * qy)
    R[2, 1] = 2 * (qy * qz + qw * qx)
    R[2, 2] = 1 - 2 * (qx * qx + qy * qy)
    return qw, qx, qy, qz, inv


@njit(parallel=True, fastmath=FASTMATH, cache=True)
def project_fwd(means, quats, scales, viewmats, Ks, width, height, near, far, eps2d, opacities, radius_clip,
                means2d, conics, depths, cov2d, valid, radii):
    """Projects ``means [N, 3]``, ``quats [N, 4]`` (wxyz) and ``scales [N, 3]`` into the views ``viewmats
    [C, 4, 4]`` (world-to-camera) and ``Ks [C, 3, 3]`` (both float64) in float64 maths. Writes ``means2d [C, N, 2]``,
    ``conics [C, N, 3]``, ``depths [C, N]``, ``cov2d [C, N, 3]``, ``valid [C, N]`` (as
    :class:`~twoxplat.render.projection.Projected`; outputs may be float32) and ``radii [C, N, 2]`` int32 as
    :func:`twoxplat.render.projection.compute_radii` computes them from ``opacities [C, N]`` (0 = culled)."""
    C = viewmats.shape[0]
    N = means.shape[0]
    for ch in prange(CHUNKS):
        R = np.empty((3, 3))
        M = np.empty((3, 3))
        Mc = np.empty((3, 3))
        n0, n1 = chunk_range(ch, N)
        for n in range(n0, n1):
            _rotation(quats, n, R)
            for i in range(3):
                for j in range(3):
                    M[i, j] = R[i, j] * scales[n, j]
            for c in range(C):
                V = viewmats[c]
                X = V[0, 0] * means[n, 0] + V[0, 1] * means[n, 1] + V[0, 2] * means[n, 2] + V[0, 3]
                Y = V[1, 0] * means[n, 0] + V[1, 1] * means[n, 1] + V[1, 2] * means[n, 2] + V[1, 3]
                Z = V[2, 0] * means[n, 0] + V[2, 1] * means[n, 1] + V[2, 2] * means[n, 2] + V[2, 3]
                depths[c, n] = Z
                valid[c, n] = False
                radii[c, n, 0] = 0
                radii[c, n, 1] = 0
                if not (Z > near and Z < far):
                    continue
                for i in range(3):
                    for j in range(3):
                        Mc[i, j] = V[i, 0] * M[0, j] + V[i, 1] * M[1, j] + V[i, 2] * M[2, j]
                fx, fy, cx, cy = Ks[c, 0, 0], Ks[c, 1, 1], Ks[c, 0, 2], Ks[c, 1, 2]
                txc = min(max(X / Z, -(cx + 0.15 * width) / fx), (1.15 * width - cx) / fx)
                tyc = min(max(Y / Z, -(cy + 0.15 * height) / fy), (1.15 * height - cy) / fy)
                A = fx / Z
                B = fy / Z
                cxx = eps2d
                cxy = 0.0
                cyy = eps2d
                for j in range(3):
                    u = A * (Mc[0, j] - txc * Mc[2, j])
                    w = B * (Mc[1, j] - tyc * Mc[2, j])
                    cxx += u * u
                    cxy += u * w
                    cyy += w * w
                det = cxx * cyy - cxy * cxy
                if not (det > 0 and math.isfinite(det) and math.isfinite(X) and math.isfinite(Y)):
                    continue
                valid[c, n] = True
                mx = fx * X / Z + cx
                my = fy * Y / Z + cy
                means2d[c, n, 0] = mx
                means2d[c, n, 1] = my
                conics[c, n, 0] = cyy / det
                conics[c, n, 1] = -cxy / det
                conics[c, n, 2] = cxx / det
                cov2d[c, n, 0] = cxx
                cov2d[c, n, 1] = cxy
                cov2d[c, n, 2] = cyy
                o = np.float64(opacities[c, n])
                if not o >= ALPHA_THRESHOLD:
                    continue
                extend = min(math.sqrt(2.0 * math.log(o / ALPHA_THRESHOLD)), MAX_EXTEND)
                rx = np.ceil(extend * math.sqrt(max(cxx, 0.0)))
                ry = np.ceil(extend * math.sqrt(max(cyy, 0.0)))
                if (rx <= radius_clip and ry <= radius_clip) or not (math.isfinite(rx) and math.isfinite(ry)):
                    continue
                if mx + rx > 0 and mx - rx < width and my + ry > 0 and my - ry < height:
                    radii[c, n, 0] = np.int32(rx)
                    radii[c, n, 1] = np.int32(ry)


@njit(parallel=True, fastmath=FASTMATH, cache=True)
def project_bwd(means, quats, scales, viewmats, Ks, width, height, eps2d, valid, v_means2d, v_conics, v_depths,
                v_means, v_quats, v_scales, v_view_parts, v_K_parts):
    """Backward of :func:`project_fwd` given ``v_means2d [C, N, 2]``, ``v_conics [C, N, 3]`` and ``v_depths [C, N]``.
    Per-Gaussian gradients ``v_means [N, 3]``, ``v_quats [N, 4]``, ``v_scales [N, 3]`` are written directly;
    per-view gradients (``v_view_parts [chunks, C, 3, 4]``, the top rows of viewmats; ``v_K_parts [chunks, C, 4]``
    = fx, fy, cx, cy) are added per fixed chunk (float64)."""
    # The same chunks and scratch as project_fwd (a deliberate repeat: each kernel stays self-contained for numba).
    C = viewmats.shape[0]
    N = means.shape[0]
    for ch in prange(CHUNKS):
        R = np.empty((3, 3))
        M = np.empty((3, 3))
        Mc = np.empty((3, 3))
        v_Mc = np.empty((3, 3))
        v_M = np.empty((3, 3))
        n0, n1 = chunk_range(ch, N)
        for n in range(n0, n1):
            qw, qx, qy, qz, inv = _rotation(quats, n, R)
            for i in range(3):
                for j in range(3):
                    M[i, j] = R[i, j] * scales[n, j]
            v_M[:, :] = 0.0
            vmx = vmy = vmz = 0.0
            for c in range(C):
                if not valid[c, n]:
                    continue
                V = viewmats[c]
                X = V[0, 0] * means[n, 0] + V[0, 1] * means[n, 1] + V[0, 2] * means[n, 2] + V[0, 3]
                Y = V[1, 0] * means[n, 0] + V[1, 1] * means[n, 1] + V[1, 2] * means[n, 2] + V[1, 3]
                Z = V[2, 0] * means[n, 0] + V[2, 1] * means[n, 1] + V[2, 2] * means[n, 2] + V[2, 3]
                for i in range(3):
                    for j in range(3):
                        Mc[i, j] = V[i, 0] * M[0, j] + V[i, 1] * M[1, j] + V[i, 2] * M[2, j]
                fx, fy, cx, cy = Ks[c, 0, 0], Ks[c, 1, 1], Ks[c, 0, 2], Ks[c, 1, 2]
                lxp = (1.15 * width - cx) / fx
                lxn = (cx + 0.15 * width) / fx
                lyp = (1.15 * height - cy) / fy
                lyn = (cy + 0.15 * height) / fy
                rx, ry = X / Z, Y / Z
                txc = min(max(rx, -lxn), lxp)
                tyc = min(max(ry, -lyn), lyp)
                A, B = fx / Z, fy / Z
                u0 = A * (Mc[0, 0] - txc * Mc[2, 0])
                u1 = A * (Mc[0, 1] - txc * Mc[2, 1])
                u2 = A * (Mc[0, 2] - txc * Mc[2, 2])
                w0 = B * (Mc[1, 0] - tyc * Mc[2, 0])
                w1 = B * (Mc[1, 1] - tyc * Mc[2, 1])
                w2 = B * (Mc[1, 2] - tyc * Mc[2, 2])
                cxx = eps2d + u0 * u0 + u1 * u1 + u2 * u2
                cxy = u0 * w0 + u1 * w1 + u2 * w2
                cyy = eps2d + w0 * w0 + w1 * w1 + w2 * w2
                det = cxx * cyy - cxy * cxy
                id2 = 1.0 / (det * det)
                va, vb, vc = v_conics[c, n, 0], v_conics[c, n, 1], v_conics[c, n, 2]
                # conic (a, b, c) = (cyy, -cxy, cxx) / det
                v_cxx = -va * cyy * cyy * id2 + vb * cxy * cyy * id2 + vc * (1.0 / det - cxx * cyy * id2)
                v_cyy = va * (1.0 / det - cyy * cxx * id2) + vb * cxy * cxx * id2 - vc * cxx * cxx * id2
                v_cxy = 2.0 * cxy * id2 * (va * cyy + vc * cxx) - vb * (1.0 / det + 2.0 * cxy * cxy * id2)
                vu0 = 2.0 * v_cxx * u0 + v_cxy * w0
                vu1 = 2.0 * v_cxx * u1 + v_cxy * w1
                vu2 = 2.0 * v_cxx * u2 + v_cxy * w2
                vw0 = 2.0 * v_cyy * w0 + v_cxy * u0
                vw1 = 2.0 * v_cyy * w1 + v_cxy * u1
                vw2 = 2.0 * v_cyy * w2 + v_cxy * u2
                # u_j = A (Mc0j - txc Mc2j), w_j = B (Mc1j - tyc Mc2j)
                v_Mc[0, 0], v_Mc[0, 1], v_Mc[0, 2] = A * vu0, A * vu1, A * vu2
                v_Mc[1, 0], v_Mc[1, 1], v_Mc[1, 2] = B * vw0, B * vw1, B * vw2
                v_Mc[2, 0] = -A * txc * vu0 - B * tyc * vw0
                v_Mc[2, 1] = -A * txc * vu1 - B * tyc * vw1
                v_Mc[2, 2] = -A * txc * vu2 - B * tyc * vw2
                v_txc = -A * (Mc[2, 0] * vu0 + Mc[2, 1] * vu1 + Mc[2, 2] * vu2)
                v_tyc = -B * (Mc[2, 0] * vw0 + Mc[2, 1] * vw1 + Mc[2, 2] * vw2)
                v_A = (u0 * vu0 + u1 * vu1 + u2 * vu2) / A
                v_B = (w0 * vw0 + w1 * vw1 + w2 * vw2) / B
                v_fx = v_A / Z
                v_fy = v_B / Z
                v_Z = -(v_A * fx + v_B * fy) / (Z * Z)
                v_cx = 0.0
                v_cy = 0.0
                v_rx = 0.0
                v_ry = 0.0
                if rx < -lxn:  # clamped: the gradient goes to the limit (cx + 0.15 W) / fx
                    v_cx -= v_txc / fx
                    v_fx += v_txc * (cx + 0.15 * width) / (fx * fx)
                elif rx > lxp:  # limit (1.15 W - cx) / fx
                    v_cx -= v_txc / fx
                    v_fx -= v_txc * (1.15 * width - cx) / (fx * fx)
                else:
                    v_rx = v_txc
                if ry < -lyn:
                    v_cy -= v_tyc / fy
                    v_fy += v_tyc * (cy + 0.15 * height) / (fy * fy)
                elif ry > lyp:
                    v_cy -= v_tyc / fy
                    v_fy -= v_tyc * (1.15 * height - cy) / (fy * fy)
                else:
                    v_ry = v_tyc
                # means2d = (fx X / Z + cx, fy Y / Z + cy)
                vm0, vm1 = v_means2d[c, n, 0], v_means2d[c, n, 1]
                v_fx += vm0 * rx
                v_fy += vm1 * ry
                v_cx += vm0
                v_cy += vm1
                v_rx += vm0 * fx
                v_ry += vm1 * fy
                v_X = v_rx / Z
                v_Y = v_ry / Z
                v_Z += -(v_rx * X + v_ry * Y) / (Z * Z) + v_depths[c, n]
                # p = V mean + t ; Mc = V M
                for i in range(3):
                    vp = v_X if i == 0 else (v_Y if i == 1 else v_Z)
                    for j in range(3):
                        v_view_parts[ch, c, i, j] += vp * means[n, j] + \
                            v_Mc[i, 0] * M[j, 0] + v_Mc[i, 1] * M[j, 1] + v_Mc[i, 2] * M[j, 2]
                    v_view_parts[ch, c, i, 3] += vp
                vmx += V[0, 0] * v_X + V[1, 0] * v_Y + V[2, 0] * v_Z
                vmy += V[0, 1] * v_X + V[1, 1] * v_Y + V[2, 1] * v_Z
                vmz += V[0, 2] * v_X + V[1, 2] * v_Y + V[2, 2] * v_Z
                for i in range(3):
                    for j in range(3):
                        v_M[i, j] += V[0, i] * v_Mc[0, j] + V[1, i] * v_Mc[1, j] + V[2, i] * v_Mc[2, j]
                v_K_parts[ch, c, 0] += v_fx
                v_K_parts[ch, c, 1] += v_fy
                v_K_parts[ch, c, 2] += v_cx
                v_K_parts[ch, c, 3] += v_cy
            v_means[n, 0] = vmx
            v_means[n, 1] = vmy
            v_means[n, 2] = vmz
            # M_ij = R_ij s_j
            for j in range(3):
                v_scales[n, j] = v_M[0, j] * R[0, j] + v_M[1, j] * R[1, j] + v_M[2, j] * R[2, j]
            g00, g01, g02 = v_M[0, 0] * scales[n, 0], v_M[0, 1] * scales[n, 1], v_M[0, 2] * scales[n, 2]
            g10, g11, g12 = v_M[1, 0] * scales[n, 0], v_M[1, 1] * scales[n, 1], v_M[1, 2] * scales[n, 2]
            g20, g21, g22 = v_M[2, 0] * scales[n, 0], v_M[2, 1] * scales[n, 1], v_M[2, 2] * scales[n, 2]
            vw = 2.0 * (-qz * g01 + qy * g02 + qz * g10 - qx * g12 - qy * g20 + qx * g21)
            vx = 2.0 * (qy * g01 + qz * g02 + qy * g10 - 2 * qx * g11 - qw * g12 + qz * g20 + qw * g21 - 2 * qx * g22)
            vy = 2.0 * (-2 * qy * g00 + qx * g01 + qw * g02 + qx * g10 + qz * g12 - qw * g20 + qz * g21 - 2 * qy * g22)
            vz = 2.0 * (-2 * qz * g00 - qw * g01 + qx * g02 + qw * g10 - 2 * qz * g11 + qy * g12 + qx * g20 + qy * g21)
            # q̂ = q / |q|
            dot = qw * vw + qx * vx + qy * vy + qz * vz
            v_quats[n, 0] = (vw - qw * dot) * inv
            v_quats[n, 1] = (vx - qx * dot) * inv
            v_quats[n, 2] = (vy - qy * dot) * inv
            v_quats[n, 3] = (vz - qz * dot) * inv
