"""Numba kernels of the compiled CPU projection: projection.py's EWA projection, forward
and backward; numba_rasterizer.py is their torch front end.

Forward follows `projection.project` operation for operation in float32 (the camera
point, R Sigma R^T, the clamped Jacobian, the dilated 2D covariance and its inverse).
Backward is the chain rule through the same steps, written out, with gradients for the
means, the 3D covariances and the world-to-camera matrices. It matches autograd through
`project` in its conventions too: the covariance gradient has the layout autograd gives
(only the six entries R Sigma R^T is read at, turned back by R), and at a clamped
Jacobian the position gets no gradient through it.

Both loop over blocks of Gaussians (one thread each), then cameras, then the block's
Gaussians. A block is small enough for its gradient rows to stay in cache while every
camera adds to them. The innermost loop is straight-line code (selections are
conditional expressions, 3x3 matrices are 9-tuples, row-major) with no allocation in it;
LLVM compiles it to scalar code, not SIMD, so the means and covariances are read as they
come, a row per Gaussian.
"""

from __future__ import annotations

import numpy as np
from numba import prange

from .numba_kernels import _jit
from .projection import DILATION_PX2

_DILATION = np.float32(DILATION_PX2)
# Gaussians per block: the block's gradient rows (12 float64 each) stay in the L1/L2 cache.
BLOCK = 512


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
def _rotation(viewmats, c):
    """Camera c's rotation as a 9-tuple and its translation."""
    v = viewmats[c]
    return (v[0, 0], v[0, 1], v[0, 2], v[1, 0], v[1, 1], v[1, 2], v[2, 0], v[2, 1], v[2, 2]), \
        (v[0, 3], v[1, 3], v[2, 3])


@_jit()
def _matmul(a, b):
    """a b for 9-tuples: out[i, j] = a[i, 0] b[0, j] + a[i, 1] b[1, j] + a[i, 2] b[2, j]."""
    return (a[0] * b[0] + a[1] * b[3] + a[2] * b[6], a[0] * b[1] + a[1] * b[4] + a[2] * b[7],
            a[0] * b[2] + a[1] * b[5] + a[2] * b[8], a[3] * b[0] + a[4] * b[3] + a[5] * b[6],
            a[3] * b[1] + a[4] * b[4] + a[5] * b[7], a[3] * b[2] + a[4] * b[5] + a[5] * b[8],
            a[6] * b[0] + a[7] * b[3] + a[8] * b[6], a[6] * b[1] + a[7] * b[4] + a[8] * b[7],
            a[6] * b[2] + a[7] * b[5] + a[8] * b[8])


@_jit()
def _transpose(a):
    return a[0], a[3], a[6], a[1], a[4], a[7], a[2], a[5], a[8]


@_jit()
def _covariance(covars, n):
    return (covars[n, 0], covars[n, 1], covars[n, 2], covars[n, 3], covars[n, 4], covars[n, 5],
            covars[n, 6], covars[n, 7], covars[n, 8])


@_jit()
def _camera_point(means, n, R, t):
    """Gaussian n's mean in the camera's frame: R m + t."""
    m0, m1, m2 = means[n, 0], means[n, 1], means[n, 2]
    return R[0] * m0 + R[1] * m1 + R[2] * m2 + t[0], R[3] * m0 + R[4] * m1 + R[5] * m2 + t[1], \
        R[6] * m0 + R[7] * m1 + R[8] * m2 + t[2]


@_jit()
def _jacobian(x, y, zs, fx, fy, lxp, lxn, lyp, lyn):
    """The EWA Jacobian's four non-zero entries at the point (x, y, zs) clamped to a little
    beyond the image (zs: the depth, or 1 where the Gaussian is not seen), with the clamped
    tx, ty, the clamped x / z, y / z and whether each was clamped."""
    rx, ry = x / zs, y / zs
    clx, cly = max(min(rx, lxp), -lxn), max(min(ry, lyp), -lyn)
    tx, ty = zs * clx, zs * cly
    z2 = zs * zs
    return (fx / zs, -fx * tx / z2, fy / zs, -fy * ty / z2), (tx, ty, clx, cly, clx != rx, cly != ry)


@_jit()
def _covariance_2d(j, cov):
    """J cov J^T (xx, xy, yy) plus the dilation, J's zeros written out; cov is R S R^T."""
    j00, j02, j11, j12 = j
    two = np.float32(2.0)
    cxx = j00 * j00 * cov[0] + two * j00 * j02 * cov[2] + j02 * j02 * cov[8] + _DILATION
    cxy = j00 * j11 * cov[1] + j00 * j12 * cov[2] + j02 * j11 * cov[5] + j02 * j12 * cov[8]
    cyy = j11 * j11 * cov[4] + two * j11 * j12 * cov[5] + j12 * j12 * cov[8] + _DILATION
    return cxx, cxy, cyy


@_jit(parallel=True)
def project_forward(means, covars, viewmats, Ks, width, height, near_plane, far_plane,
                    means2d, conics, depths, cov2d, visible):
    """Fill means2d (C,N,2), conics (C,N,3), depths (C,N), cov2d (C,N,3) and visible (C,N),
    allocated by the caller, as projection.project returns them, from means (N, 3) and
    covariances (N, 9, row-major)."""
    num_cams, num_gauss = viewmats.shape[0], means.shape[0]
    near, far = np.float32(near_plane), np.float32(far_plane)
    constants = _camera_constants(Ks, width, height)
    one, zero = np.float32(1.0), np.float32(0.0)
    for block in prange((num_gauss + BLOCK - 1) // BLOCK):
        for c in range(num_cams):
            R, t = _rotation(viewmats, c)
            fx, fy, cx, cy, lxp, lxn, lyp, lyn = constants[c]
            for n in range(block * BLOCK, min((block + 1) * BLOCK, num_gauss)):
                x, y, z = _camera_point(means, n, R, t)
                in_range = (z > near) & (z < far)
                zs = z if in_range else one  # avoids dividing by ~0; masked out below
                cov = _matmul(R, _transpose(_matmul(R, _transpose(_covariance(covars, n)))))  # R (S R^T)
                j, _ = _jacobian(x, y, zs, fx, fy, lxp, lxn, lyp, lyn)
                cxx, cxy, cyy = _covariance_2d(j, cov)
                det = cxx * cyy - cxy * cxy
                is_seen = in_range & (det > zero)
                ds = det if is_seen else one
                conics[c, n, 0], conics[c, n, 1], conics[c, n, 2] = cyy / ds, -cxy / ds, cxx / ds
                means2d[c, n, 0], means2d[c, n, 1] = fx * x / zs + cx, fy * y / zs + cy
                depths[c, n] = z
                cov2d[c, n, 0], cov2d[c, n, 1], cov2d[c, n, 2] = cxx, cxy, cyy
                visible[c, n] = is_seen


@_jit(fastmath={"reassoc"})
def _plus(total, value):
    """total + value, in any order: lets LLVM keep a partial sum per SIMD lane."""
    return total + value


@_jit(parallel=True)
def project_backward(means, covars, viewmats, Ks, width, height, visible, grad_means2d, grad_conics, grad_depths,
                     grad_means, grad_covars, grad_view_blocks):
    """Gradients of the loss through project_forward, given those of its means2d, conics and
    depths: into grad_means (N, 3) and grad_covars (N, 9), float64, zeroed by the caller
    (sums over the cameras), and per block of Gaussians b into grad_view_blocks[b] (C, 12:
    the rotation's gradient row-major, then the translation's). An empty grad_covars (0, 9)
    asks for no covariance gradient (fixed covariances, as in alignment and
    post-optimisation). Invisible pairs give none: nothing downstream reads them. Each
    pair's forward quantities are computed again here rather than kept from the forward
    pass: a few dozen flops against a (C, N, 3, 3) camera covariance in memory."""
    num_cams, num_gauss = viewmats.shape[0], means.shape[0]
    covariance_grads = grad_covars.shape[0] > 0
    constants = _camera_constants(Ks, width, height)
    zero, one, two = np.float32(0.0), np.float32(1.0), np.float32(2.0)
    for block in prange(grad_view_blocks.shape[0]):
        for c in range(num_cams):
            R, t = _rotation(viewmats, c)
            fx, fy, cx, cy, lxp, lxn, lyp, lyn = constants[c]
            v0 = v1 = v2 = v3 = v4 = v5 = v6 = v7 = v8 = v9 = v10 = v11 = 0.0  # this block's share, float64
            for n in range(block * BLOCK, min((block + 1) * BLOCK, num_gauss)):
                S = _covariance(covars, n)
                vis = visible[c, n]
                x, y, z = _camera_point(means, n, R, t)
                zs = z if vis else one  # invisible pairs only need finite values: their gradients are zero
                cov = _matmul(R, _transpose(_matmul(R, _transpose(S))))  # R (S R^T)
                (j00, j02, j11, j12), (tx, ty, clx, cly, out_x, out_y) = _jacobian(x, y, zs, fx, fy, lxp, lxn, lyp, lyn)
                cxx, cxy, cyy = _covariance_2d((j00, j02, j11, j12), cov)
                det = cxx * cyy - cxy * cxy
                det = det if vis else one
                # conics = (cyy, -cxy, cxx) / det; invisible pairs pass on zeros from here
                ga = grad_conics[c, n, 0] if vis else zero
                gb = grad_conics[c, n, 1] if vis else zero
                gc = grad_conics[c, n, 2] if vis else zero
                gu = grad_means2d[c, n, 0] if vis else zero
                gv = grad_means2d[c, n, 1] if vis else zero
                gd = grad_depths[c, n] if vis else zero
                g_det = -(ga * cyy - gb * cxy + gc * cxx) / (det * det)
                g_cxx = gc / det + g_det * cyy
                g_cyy = ga / det + g_det * cxx
                g_cxy = -gb / det - two * g_det * cxy
                # the 2D covariance, at the camera covariance (its six read entries) and at the Jacobian
                G = (g_cxx * j00 * j00, g_cxy * j00 * j11, g_cxx * two * j00 * j02 + g_cxy * j00 * j12,
                     zero, g_cyy * j11 * j11, g_cxy * j02 * j11 + g_cyy * two * j11 * j12,
                     zero, zero, g_cxx * j02 * j02 + g_cxy * j02 * j12 + g_cyy * j12 * j12)
                s = cov
                g_j00 = g_cxx * two * (j00 * s[0] + j02 * s[2]) + g_cxy * (j11 * s[1] + j12 * s[2])
                g_j02 = g_cxx * two * (j00 * s[2] + j02 * s[8]) + g_cxy * (j11 * s[5] + j12 * s[8])
                g_j11 = g_cyy * two * (j11 * s[4] + j12 * s[5]) + g_cxy * (j00 * s[1] + j02 * s[5])
                g_j12 = g_cyy * two * (j11 * s[5] + j12 * s[8]) + g_cxy * (j00 * s[2] + j02 * s[8])
                # J = [[fx/z, 0, -fx tx/z^2], [0, fy/z, -fy ty/z^2]], tx = z clamp(x/z), ty likewise
                z2 = zs * zs
                g_tx = -g_j02 * fx / z2
                g_ty = -g_j12 * fy / z2
                g_x = zero if out_x else g_tx
                g_y = zero if out_y else g_ty
                g_z = -g_j00 * fx / z2 - g_j11 * fy / z2 + two * (g_j02 * fx * tx + g_j12 * fy * ty) / (z2 * zs)
                g_z += (g_tx * clx if out_x else zero) + (g_ty * cly if out_y else zero)  # tx = z * limit
                # means2d = (fx x / z + cx, fy y / z + cy); depths = z
                g_x += gu * fx / zs
                g_y += gv * fy / zs
                g_z += -(gu * fx * x + gv * fy * y) / z2 + gd
                # p = R m + t
                grad_means[n, 0] += R[0] * g_x + R[3] * g_y + R[6] * g_z
                grad_means[n, 1] += R[1] * g_x + R[4] * g_y + R[7] * g_z
                grad_means[n, 2] += R[2] * g_x + R[5] * g_y + R[8] * g_z
                # R Sigma R^T: dSigma = R^T (G R), dR = G (R Sigma^T) + G^T (R Sigma)
                if covariance_grads:
                    gs = _matmul(_transpose(R), _matmul(G, R))
                    for i in range(9):
                        grad_covars[n, i] += gs[i]
                r_s, r_st = _matmul(R, S), _matmul(R, _transpose(S))
                a, b = _matmul(G, r_st), _matmul(_transpose(G), r_s)
                m0, m1, m2 = means[n, 0], means[n, 1], means[n, 2]
                v0 = _plus(v0, a[0] + b[0] + g_x * m0)
                v1 = _plus(v1, a[1] + b[1] + g_x * m1)
                v2 = _plus(v2, a[2] + b[2] + g_x * m2)
                v3 = _plus(v3, a[3] + b[3] + g_y * m0)
                v4 = _plus(v4, a[4] + b[4] + g_y * m1)
                v5 = _plus(v5, a[5] + b[5] + g_y * m2)
                v6 = _plus(v6, a[6] + b[6] + g_z * m0)
                v7 = _plus(v7, a[7] + b[7] + g_z * m1)
                v8 = _plus(v8, a[8] + b[8] + g_z * m2)
                v9, v10, v11 = _plus(v9, g_x), _plus(v10, g_y), _plus(v11, g_z)
            view = grad_view_blocks[block, c]
            view[0], view[1], view[2], view[3], view[4], view[5] = v0, v1, v2, v3, v4, v5
            view[6], view[7], view[8], view[9], view[10], view[11] = v6, v7, v8, v9, v10, v11
