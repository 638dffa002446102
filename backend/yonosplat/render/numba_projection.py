"""Numba kernels of the compiled CPU projection: projection.py's EWA projection, forward
and backward; numba_rasterizer.py is their torch front end.

Forward follows `projection.project` operation for operation in float32 (the camera
point, R Sigma R^T, the clamped Jacobian, the dilated 2D covariance and its inverse).
Backward is the chain rule through the same steps, written out, with gradients for the
means, the 3D covariances and the world-to-camera matrices. It matches autograd through
`project` in its conventions too: the covariance gradient has the layout autograd gives
(only the six entries R Sigma R^T is read at, turned back by R), and at a clamped
Jacobian the position gets no gradient through it.

Each thread takes a block of Gaussians with all their cameras, so a Gaussian's gradient
has one writer; each block sums its own share of the camera gradients, in float64.
"""

from __future__ import annotations

import numpy as np
from numba import prange

from .numba_kernels import _jit
from .projection import DILATION_PX2

_DILATION = np.float32(DILATION_PX2)


@_jit()
def _camera_constants(Ks, width, height):
    """Per camera (C, 8): fx, fy, cx, cy and the Jacobian's clamping limits (x+, x-, y+, y-),
    as projection.py computes them."""
    out = np.empty((Ks.shape[0], 8), np.float32)
    w, h = np.float32(width), np.float32(height)
    margin, half = np.float32(0.3), np.float32(0.5)
    for c in range(Ks.shape[0]):
        fx, fy, cx, cy = Ks[c, 0, 0], Ks[c, 1, 1], Ks[c, 0, 2], Ks[c, 1, 2]
        out[c, 0], out[c, 1], out[c, 2], out[c, 3] = fx, fy, cx, cy
        out[c, 4] = (w - cx) / fx + margin * (half * w / fx)
        out[c, 5] = cx / fx + margin * (half * w / fx)
        out[c, 6] = (h - cy) / fy + margin * (half * h / fy)
        out[c, 7] = cy / fy + margin * (half * h / fy)
    return out


@_jit()
def _camera_point(viewmats, c, means, n):
    """Gaussian n's mean in camera c's frame: R m + t."""
    view = viewmats[c]
    x = view[0, 0] * means[n, 0] + view[0, 1] * means[n, 1] + view[0, 2] * means[n, 2] + view[0, 3]
    y = view[1, 0] * means[n, 0] + view[1, 1] * means[n, 1] + view[1, 2] * means[n, 2] + view[1, 3]
    z = view[2, 0] * means[n, 0] + view[2, 1] * means[n, 1] + view[2, 2] * means[n, 2] + view[2, 3]
    return x, y, z


@_jit()
def _rotated_covariance(R, S, out):
    """out = R S R^T (3x3 arrays), as R (S R^T)."""
    half = np.empty((3, 3), np.float32)
    for i in range(3):
        for j in range(3):
            half[i, j] = S[i, 0] * R[j, 0] + S[i, 1] * R[j, 1] + S[i, 2] * R[j, 2]
    for i in range(3):
        for j in range(3):
            out[i, j] = R[i, 0] * half[0, j] + R[i, 1] * half[1, j] + R[i, 2] * half[2, j]


@_jit()
def _jacobian(x, y, z, fx, fy, lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg):
    """The EWA Jacobian's four non-zero entries at the clamped point, with the clamped
    tx, ty and whether each was clamped."""
    rx, ry = x / z, y / z
    clamped_x = max(min(rx, lim_x_pos), -lim_x_neg)
    clamped_y = max(min(ry, lim_y_pos), -lim_y_neg)
    tx, ty = z * clamped_x, z * clamped_y
    z2 = z * z
    return (fx / z, -fx * tx / z2, fy / z, -fy * ty / z2, tx, ty, clamped_x, clamped_y,
            clamped_x != rx, clamped_y != ry)


@_jit()
def _covariance_2d(j00, j02, j11, j12, s):
    cxx = j00 * j00 * s[0, 0] + np.float32(2.0) * j00 * j02 * s[0, 2] + j02 * j02 * s[2, 2] + _DILATION
    cxy = j00 * j11 * s[0, 1] + j00 * j12 * s[0, 2] + j02 * j11 * s[1, 2] + j02 * j12 * s[2, 2]
    cyy = j11 * j11 * s[1, 1] + np.float32(2.0) * j11 * j12 * s[1, 2] + j12 * j12 * s[2, 2] + _DILATION
    return cxx, cxy, cyy


@_jit(parallel=True)
def project_forward(means, covars, viewmats, Ks, width, height, near_plane, far_plane,
                    means2d, conics, depths, cov2d, visible):
    """Fill means2d (C,N,2), conics (C,N,3), depths (C,N), cov2d (C,N,3) and visible (C,N),
    allocated by the caller, as projection.project returns them."""
    num_cams, num_gauss = viewmats.shape[0], means.shape[0]
    near, far = np.float32(near_plane), np.float32(far_plane)
    constants = _camera_constants(Ks, width, height)
    for n in prange(num_gauss):
        cov_cam = np.empty((3, 3), np.float32)
        for c in range(num_cams):
            R = viewmats[c, :3, :3]
            fx, fy, cx, cy, lxp, lxn, lyp, lyn = constants[c]
            x, y, z = _camera_point(viewmats, c, means, n)
            seen = (z > near) & (z < far)
            zs = z if seen else np.float32(1.0)
            _rotated_covariance(R, covars[n], cov_cam)
            j00, j02, j11, j12, tx, ty, _, _, _, _ = _jacobian(x, y, zs, fx, fy, lxp, lxn, lyp, lyn)
            cxx, cxy, cyy = _covariance_2d(j00, j02, j11, j12, cov_cam)
            det = cxx * cyy - cxy * cxy
            seen = seen & (det > np.float32(0.0))
            ds = det if seen else np.float32(1.0)
            conics[c, n, 0], conics[c, n, 1], conics[c, n, 2] = cyy / ds, -cxy / ds, cxx / ds
            means2d[c, n, 0], means2d[c, n, 1] = fx * x / zs + cx, fy * y / zs + cy
            depths[c, n] = z
            cov2d[c, n, 0], cov2d[c, n, 1], cov2d[c, n, 2] = cxx, cxy, cyy
            visible[c, n] = seen


@_jit(parallel=True)
def project_backward(means, covars, viewmats, Ks, width, height, visible, grad_means2d, grad_conics, grad_depths,
                     want_means, want_covars, want_view, grad_means, grad_covars, grad_view_blocks):
    """Gradients of the loss through project_forward, given those of its means2d, conics and
    depths: into grad_means (N,3) and grad_covars (N,3,3), and per block of Gaussians b into
    grad_view_blocks[b] (C, 12: the rotation's gradient row-major, then the translation's);
    each only where want_* says it is needed, and left at zero otherwise (pose alignment
    needs the cameras' alone). Invisible pairs get none: nothing downstream reads them. Each pair's forward quantities
    are computed again here rather than kept from the forward pass: a few dozen flops
    against a (C, N, 3, 3) camera covariance in memory."""
    num_cams, num_gauss = viewmats.shape[0], means.shape[0]
    blocks = grad_view_blocks.shape[0]
    constants = _camera_constants(Ks, width, height)
    for block in prange(blocks):
        cov_cam = np.empty((3, 3), np.float32)
        g_cam = np.empty((3, 3), np.float32)  # gradient at R Sigma R^T (its six read entries)
        gs = np.empty((3, 3), np.float64)  # gradient at Sigma, summed over the cameras
        gp = np.empty(3, np.float32)  # gradient at the camera-space point
        g_r, r_s, r_st = np.empty((3, 3), np.float32), np.empty((3, 3), np.float32), np.empty((3, 3), np.float32)
        for n in range(block * num_gauss // blocks, (block + 1) * num_gauss // blocks):
            S = covars[n]
            gm0 = gm1 = gm2 = 0.0
            gs[:] = 0.0
            for c in range(num_cams):
                if not visible[c, n]:
                    continue
                R = viewmats[c, :3, :3]
                fx, fy, cx, cy, lxp, lxn, lyp, lyn = constants[c]
                x, y, z = _camera_point(viewmats, c, means, n)
                _rotated_covariance(R, S, cov_cam)
                j00, j02, j11, j12, tx, ty, clx, cly, out_x, out_y = _jacobian(x, y, z, fx, fy, lxp, lxn, lyp, lyn)
                cxx, cxy, cyy = _covariance_2d(j00, j02, j11, j12, cov_cam)
                det = cxx * cyy - cxy * cxy
                # conics = (cyy, -cxy, cxx) / det
                ga, gb, gc = grad_conics[c, n, 0], grad_conics[c, n, 1], grad_conics[c, n, 2]
                g_det = -(ga * cyy - gb * cxy + gc * cxx) / (det * det)
                g_cxx = gc / det + g_det * cyy
                g_cyy = ga / det + g_det * cxx
                g_cxy = -gb / det - np.float32(2.0) * g_det * cxy
                # the 2D covariance, at the camera covariance and at the Jacobian
                s = cov_cam
                g_cam[:] = 0.0
                g_cam[0, 0] = g_cxx * j00 * j00
                g_cam[0, 1] = g_cxy * j00 * j11
                g_cam[0, 2] = g_cxx * np.float32(2.0) * j00 * j02 + g_cxy * j00 * j12
                g_cam[1, 1] = g_cyy * j11 * j11
                g_cam[1, 2] = g_cxy * j02 * j11 + g_cyy * np.float32(2.0) * j11 * j12
                g_cam[2, 2] = g_cxx * j02 * j02 + g_cxy * j02 * j12 + g_cyy * j12 * j12
                g_j00 = g_cxx * np.float32(2.0) * (j00 * s[0, 0] + j02 * s[0, 2]) + g_cxy * (j11 * s[0, 1] + j12 * s[0, 2])
                g_j02 = g_cxx * np.float32(2.0) * (j00 * s[0, 2] + j02 * s[2, 2]) + g_cxy * (j11 * s[1, 2] + j12 * s[2, 2])
                g_j11 = g_cyy * np.float32(2.0) * (j11 * s[1, 1] + j12 * s[1, 2]) + g_cxy * (j00 * s[0, 1] + j02 * s[1, 2])
                g_j12 = g_cyy * np.float32(2.0) * (j11 * s[1, 2] + j12 * s[2, 2]) + g_cxy * (j00 * s[0, 2] + j02 * s[2, 2])
                # J = [[fx/z, 0, -fx tx/z^2], [0, fy/z, -fy ty/z^2]], tx = z clamp(x/z), ty likewise
                z2 = z * z
                g_tx = -g_j02 * fx / z2
                g_ty = -g_j12 * fy / z2
                g_x = np.float32(0.0) if out_x else g_tx
                g_y = np.float32(0.0) if out_y else g_ty
                g_z = -g_j00 * fx / z2 - g_j11 * fy / z2 + np.float32(2.0) * (g_j02 * fx * tx + g_j12 * fy * ty) / (z2 * z)
                if out_x:  # tx = z * limit: its gradient goes to z alone
                    g_z += g_tx * clx
                if out_y:
                    g_z += g_ty * cly
                # means2d = (fx x / z + cx, fy y / z + cy); depths = z
                gu, gv = grad_means2d[c, n, 0], grad_means2d[c, n, 1]
                g_x += gu * fx / z
                g_y += gv * fy / z
                g_z += -(gu * fx * x + gv * fy * y) / z2 + grad_depths[c, n]
                # p = R m + t
                gp[0], gp[1], gp[2] = g_x, g_y, g_z
                if want_means:
                    gm0 += R[0, 0] * g_x + R[1, 0] * g_y + R[2, 0] * g_z
                    gm1 += R[0, 1] * g_x + R[1, 1] * g_y + R[2, 1] * g_z
                    gm2 += R[0, 2] * g_x + R[1, 2] * g_y + R[2, 2] * g_z
                # R Sigma R^T: dSigma = R^T (G R), dR = G (R Sigma^T) + G^T (R Sigma)
                if want_covars:
                    for i in range(3):
                        for j in range(3):
                            g_r[i, j] = g_cam[i, 0] * R[0, j] + g_cam[i, 1] * R[1, j] + g_cam[i, 2] * R[2, j]
                    for i in range(3):
                        for j in range(3):
                            gs[i, j] += R[0, i] * g_r[0, j] + R[1, i] * g_r[1, j] + R[2, i] * g_r[2, j]
                if want_view:
                    view = grad_view_blocks[block, c]
                    for i in range(3):
                        view[9 + i] += gp[i]
                        for j in range(3):
                            view[3 * i + j] += gp[i] * means[n, j]
                    for i in range(3):
                        for j in range(3):
                            r_s[i, j] = R[i, 0] * S[0, j] + R[i, 1] * S[1, j] + R[i, 2] * S[2, j]
                            r_st[i, j] = R[i, 0] * S[j, 0] + R[i, 1] * S[j, 1] + R[i, 2] * S[j, 2]
                    for i in range(3):
                        for j in range(3):
                            view[3 * i + j] += (g_cam[i, 0] * r_st[0, j] + g_cam[i, 1] * r_st[1, j]
                                                + g_cam[i, 2] * r_st[2, j] + g_cam[0, i] * r_s[0, j]
                                                + g_cam[1, i] * r_s[1, j] + g_cam[2, i] * r_s[2, j])
            grad_means[n, 0], grad_means[n, 1], grad_means[n, 2] = gm0, gm1, gm2
            for i in range(3):
                for j in range(3):
                    grad_covars[n, i, j] = gs[i, j]
