"""The pinhole model on ideal (undistorted) pixels: projection, Zhang calibration, PnP.

``K`` is the 3x3 camera matrix ``[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`` in pixels; a pose
``(rvec, tvec)`` maps board points to camera coordinates (``R_cam_board`` as a Rodrigues vector,
``t_cam_board`` in the board's unit). Calibration uses OpenCV's calibrateCamera (Zhang's closed
form + LM) with every distortion coefficient fixed to zero.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import EstimationError

__all__ = ["project", "project_jacobians", "project_views", "rodrigues", "rotation_left_jacobian",
           "calibrate_pinhole", "PinholeResult", "solve_pnp", "homography_from_pose", "fit_homography", "apply_homography", "zhang_closed_form",
           "pose_from_homography", "refine_pinhole", "calibrate_from_homographies", "fit_homographies_dlt"]

_ZERO_DIST_FLAGS = (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_FIX_K4
                    | cv2.CALIB_FIX_K5 | cv2.CALIB_FIX_K6 | cv2.CALIB_ZERO_TANGENT_DIST
                    | cv2.CALIB_FIX_S1_S2_S3_S4 | cv2.CALIB_FIX_TAUX_TAUY)


def project(p_board, K, rvec, tvec) -> np.ndarray:
    """Ideal pixels (N, 2) of board points ``p_board`` (N, 3) seen with pose (rvec, tvec)."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))
    pc = np.asarray(p_board, float) @ R.T + np.asarray(tvec, float).reshape(1, 3)
    x = pc[:, :2] / pc[:, 2:3]
    return x @ np.asarray(K, float)[:2, :2].T + np.asarray(K, float)[:2, 2]


def project_jacobians(p_board, K, rvec, tvec):
    """Ideal pixels (N, 2) and their Jacobians wrt the pose (N, 2, 6: rvec, tvec) and wrt
    (fx, fy, cx, cy) (N, 2, 4), by cv2.projectPoints without distortion."""
    q, J = cv2.projectPoints(np.asarray(p_board, float).reshape(-1, 1, 3), np.asarray(rvec, float),
                             np.asarray(tvec, float), np.asarray(K, float), None)
    n = len(p_board)
    J = J.reshape(n, 2, -1)
    return q.reshape(n, 2), J[:, :, :6], J[:, :, 6:10]


def rodrigues(rvecs, jacobian=False):
    """Rotation matrices (V, 3, 3) of Rodrigues vectors ``rvecs`` (V, 3) (OpenCV's convention),
    and with ``jacobian`` their derivatives ``dR[v, i] = dR/d rvec_i`` (V, 3, 3, 3), by
    Gallego & Yezzi's formula ``dR/dv_i = (v_i [v]x + [v x (I - R) e_i]x) R / |v|^2``
    (first order, ``I + [v]x`` and ``[e_i]x``, below |v| = 1e-12)."""
    v = np.asarray(rvecs, float).reshape(-1, 3)
    th = np.linalg.norm(v, axis=1)
    small = th < 1e-12
    ths = np.where(small, 1.0, th)
    k = v / ths[:, None]
    Kx = _skew(k)
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    R = np.eye(3) + s * Kx + (1 - c) * (Kx @ Kx)
    if small.any():  # first order below the switch: I + [v]x
        R[small] = np.eye(3) + _skew(v[small])
    if not jacobian:
        return R, None
    I = np.eye(3)
    a = np.einsum("ab,vbi->via", I, I - R)  # (V, i, 3): (I - R) e_i
    cr = np.cross(v[:, None, :], a)  # (V, i, 3): v x (I - R) e_i
    M = v[:, :, None, None] * _skew(v)[:, None] + _skew(cr)  # (V, i, 3, 3)
    dR = M @ R[:, None] / np.where(small, 1.0, th ** 2)[:, None, None, None]
    if small.any():
        dR[small] = _skew(np.eye(3))[None]
    return R, dR


def rotation_left_jacobian(rvecs):
    """Left Jacobians (V, 3, 3) of SO(3) at Rodrigues vectors ``rvecs`` (V, 3):
    ``R(v + dv) = exp([J_l dv]x) R(v)`` to first order, so ``d (R p) / d v = -[R p]x J_l``;
    ``J_l = I + (1 - cos t)/t^2 [v]x + (t - sin t)/t^3 [v]x^2``, ``t = |v|`` (Taylor series below
    t = 1e-3, error ~t^4/720)."""
    v = np.asarray(rvecs, float).reshape(-1, 3)
    t2 = np.sum(v * v, axis=1)
    t = np.sqrt(t2)
    small = t < 1e-3
    ts = np.where(small, 1.0, t)
    a = np.where(small, 0.5 - t2 / 24, (1 - np.cos(ts)) / ts ** 2)
    b = np.where(small, 1 / 6 - t2 / 120, (ts - np.sin(ts)) / ts ** 3)
    Vx = _skew(v)
    return np.eye(3) + a[:, None, None] * Vx + b[:, None, None] * (Vx @ Vx)


def _skew(w):
    """Cross-product matrices (..., 3, 3) of vectors w (..., 3)."""
    w = np.asarray(w, float)
    S = np.zeros(w.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -w[..., 2], w[..., 1]
    S[..., 1, 0], S[..., 1, 2] = w[..., 2], -w[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -w[..., 1], w[..., 0]
    return S


def project_views(p3, starts, K, rvecs, tvecs, jacobian=True):
    """Ideal pixels (N, 2) of board points ``p3`` (N, 3), view j owning rows
    ``starts[j]:starts[j+1]``, with poses ``rvecs``/``tvecs`` (V, 3), zero skew. With ``jacobian``
    also d q / d(rvec, tvec) of each point's own view (N, 2, 6) and d q / d(fx, fy, cx, cy) (N, 2, 4).
    Vectorised over points (one small matrix product per view)."""
    p3 = np.asarray(p3, float)
    R, dR = rodrigues(rvecs, jacobian)
    t = np.asarray(tvecs, float).reshape(-1, 3)
    V = len(R)
    # one matrix product per view, component-major: rows X Y Z, then d X_a / d rvec_i at 3 + a*3 + i
    ops = np.concatenate([R] + ([dR.transpose(0, 2, 1, 3).reshape(V, 9, 3)] if jacobian else []), axis=1)
    out = np.empty((ops.shape[1], len(p3)))
    for j in range(V):
        out[:, starts[j]:starts[j + 1]] = ops[j] @ p3[starts[j]:starts[j + 1]].T
    out[:3] += np.repeat(t, np.diff(starts), axis=0).T
    iz = 1.0 / out[2]
    x, y = out[0] * iz, out[1] * iz
    fx, fy = K[0, 0], K[1, 1]
    q = np.column_stack([fx * x + K[0, 2], fy * y + K[1, 2]])
    if not jacobian:
        return q, None, None
    D = out[3:].reshape(3, 3, -1)  # (a, i, N) = d X_a / d rvec_i
    fxz, fyz = fx * iz, fy * iz
    J = np.zeros((2, 10, len(p3)))  # (coordinate, [rvec, tvec, fx, fy, cx, cy], point)
    J[0, :3] = fxz * (D[0] - x * D[2])
    J[1, :3] = fyz * (D[1] - y * D[2])
    J[0, 3], J[0, 5] = fxz, -fxz * x
    J[1, 4], J[1, 5] = fyz, -fyz * y
    J[0, 6], J[1, 7], J[0, 8], J[1, 9] = x, y, 1.0, 1.0
    J = J.transpose(2, 0, 1).copy()
    return q, J[:, :, :6], J[:, :, 6:]


def homography_from_pose(K, rvec, tvec) -> np.ndarray:
    """H = K [r1 r2 t]: board (x, y, 1) -> ideal pixels, for a planar board at z = 0."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))
    H = np.asarray(K, float) @ np.column_stack([R[:, 0], R[:, 1], np.asarray(tvec, float).ravel()])
    return H / H[2, 2]


def apply_homography(H, p) -> np.ndarray:
    """H (3, 3) applied to 2-D points (N, 2)."""
    p = np.asarray(p, float)
    w = p @ H[:2, :2].T + H[:2, 2]
    z = p @ H[2, :2] + H[2, 2]
    return w / z[:, None]


def fit_homography(p_src, q_dst) -> np.ndarray:
    """Least-squares homography (normalised DLT, then OpenCV's LM refinement) mapping p_src -> q_dst."""
    ok = np.all(np.isfinite(p_src), 1) & np.all(np.isfinite(q_dst), 1)
    if ok.sum() < 4:
        raise EstimationError(f"a homography needs at least 4 points, got {int(ok.sum())}")
    H, _ = cv2.findHomography(np.asarray(p_src, float)[ok], np.asarray(q_dst, float)[ok], 0)
    if H is None or not np.all(np.isfinite(H)):
        raise EstimationError("homography estimation failed (degenerate points)")
    return H / H[2, 2]


def fit_homographies_dlt(p_src, q_views) -> np.ndarray:
    """Normalised linear (DLT) homographies p_src (N, 2) -> each of q_views (V, N, 2), NaN = missing,
    all views at once (one batched 9x9 eigen-solve). Returns (V, 3, 3) with H[2, 2] = 1."""
    q = np.asarray(q_views, float)
    V, N, _ = q.shape
    ok = np.isfinite(q[..., 0] + q[..., 1])
    cnt = ok.sum(1)
    if np.any(cnt < 4):
        raise EstimationError("a homography needs at least 4 points in every view")
    p = np.asarray(p_src, float)
    pm = p.mean(0)
    ps = np.sqrt(2) / max(np.sqrt(np.mean(np.sum((p - pm) ** 2, 1))), 1e-300)
    Tp = np.array([[ps, 0, -ps * pm[0]], [0, ps, -ps * pm[1]], [0, 0, 1]])
    w = ok.astype(float)
    qz = np.where(ok[..., None], q, 0.0)
    qm = qz.sum(1) / cnt[:, None]
    d = (qz - qm[:, None]) * w[..., None]
    qs = np.sqrt(2) / np.maximum(np.sqrt(np.einsum("vnc,vnc->v", d, d) / cnt), 1e-300)
    # M = sum_i r1 r1' + r2 r2' with r1 = (s, 0, -u s), r2 = (0, s, -v s), s = (a, b, 1): its
    # blocks are moments sum w_i f_i s s' of the 6 monomials of s s' (shared by every view, the
    # board is one template) with the per-view weights f = 1, u, v, u^2 + v^2 (one matmul)
    a = (p[:, 0] - pm[0]) * ps
    b = (p[:, 1] - pm[1]) * ps
    mono = np.column_stack([a * a, a * b, a, b * b, b, np.ones(N)])  # (N, 6)
    u = d[..., 0] * qs[:, None]
    v = d[..., 1] * qs[:, None]
    f = np.stack([w, u, v, u * u + v * v], axis=1)  # (V, 4, N)
    mom = f @ mono  # (V, 4, 6)
    sym = mom[..., [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(V, 4, 3, 3)  # each moment as a 3x3 s s'
    M = np.zeros((V, 9, 9))
    M[:, 0:3, 0:3] = M[:, 3:6, 3:6] = sym[:, 0]
    M[:, 0:3, 6:9] = M[:, 6:9, 0:3] = -sym[:, 1]
    M[:, 3:6, 6:9] = M[:, 6:9, 3:6] = -sym[:, 2]
    M[:, 6:9, 6:9] = sym[:, 3]
    _, vecs = np.linalg.eigh(M)
    Hn = vecs[:, :, 0].reshape(V, 3, 3)
    Tq_inv = np.zeros((V, 3, 3))
    Tq_inv[:, 0, 0] = Tq_inv[:, 1, 1] = 1 / qs
    Tq_inv[:, 0, 2], Tq_inv[:, 1, 2], Tq_inv[:, 2, 2] = qm[:, 0], qm[:, 1], 1.0
    H = Tq_inv @ Hn @ Tp
    return H / H[:, 2:3, 2:3]


@dataclass(frozen=True)
class PinholeResult:
    """``K`` (3x3), per-view ``rvecs``/``tvecs`` (V, 3), ``rms`` reprojection error in ideal pixels."""

    K: np.ndarray
    rvecs: np.ndarray
    tvecs: np.ndarray
    rms: float


def calibrate_pinhole(q_ideal_views, p_board, image_size, *, fix_skew=True, K0=None) -> PinholeResult:
    """Zhang calibration of ``K`` and poses from ideal pixels of each view (list of (N, 2), NaN allowed).

    Needs at least 2 views with >= 6 points each (3 views for a well-determined principal point).
    """
    obj, img = [], []
    for q in q_ideal_views:
        ok = np.all(np.isfinite(q), axis=1)
        if ok.sum() >= 6:
            obj.append(np.asarray(p_board, np.float64)[ok].astype(np.float32))
            img.append(np.asarray(q, np.float64)[ok].astype(np.float32))
    if len(obj) < 2:
        raise EstimationError(f"pinhole calibration needs at least 2 views with 6+ points, got {len(obj)}")
    flags = _ZERO_DIST_FLAGS
    K_init = None
    if K0 is not None:
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
        K_init = np.array(K0, float)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    try:
        rms, K, _, rv, tv = cv2.calibrateCamera(obj, img, tuple(int(s) for s in image_size), K_init,
                                                np.zeros(5), flags=flags, criteria=crit)
    except cv2.error as e:
        raise EstimationError(f"pinhole calibration failed: {str(e).strip().splitlines()[-1]}") from None
    # calibrateCamera returns poses only for the views it used; map back to every input view
    rvecs = np.full((len(q_ideal_views), 3), np.nan)
    tvecs = np.full((len(q_ideal_views), 3), np.nan)
    used = [i for i, q in enumerate(q_ideal_views) if np.all(np.isfinite(q), axis=1).sum() >= 6]
    for k, i in enumerate(used):
        rvecs[i] = np.ravel(rv[k])
        tvecs[i] = np.ravel(tv[k])
    return PinholeResult(np.asarray(K, float), rvecs, tvecs, float(rms))


def solve_pnp(q_ideal, p_board, K):
    """Pose (rvec, tvec) of a view from its ideal pixels by PnP (iterative LM after a planar init)."""
    ok = np.all(np.isfinite(q_ideal), axis=1)
    if ok.sum() < 4:
        raise EstimationError(f"PnP needs at least 4 points, got {int(ok.sum())}")
    obj = np.asarray(p_board, np.float64)[ok]
    img = np.asarray(q_ideal, np.float64)[ok]
    good, rvec, tvec = cv2.solvePnP(obj, img, np.asarray(K, float), None, flags=cv2.SOLVEPNP_IPPE)
    if not good:
        good, rvec, tvec = cv2.solvePnP(obj, img, np.asarray(K, float), None, flags=cv2.SOLVEPNP_ITERATIVE)
    if not good:
        raise EstimationError("PnP failed")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, np.asarray(K, float), None, rvec, tvec,
                                      (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-12))
    return rvec.ravel(), tvec.ravel()


def zhang_closed_form(homographies) -> np.ndarray:
    """Zhang's closed form (2000, section 3.1) for K (zero skew) from >= 3 homographies board -> ideal px.

    Each homography is first normalised by the image scale to keep the linear system conditioned.
    Raises EstimationError when the absolute conic is not positive definite (degenerate views).
    """
    Hs = [np.asarray(H, float) for H in homographies]
    if len(Hs) < 3:
        raise EstimationError(f"Zhang's closed form needs at least 3 views, got {len(Hs)}")
    # normalise pixels: q' = N q with N a scaling about the origin-free centre of all homographies
    c = np.mean([H[:2, 2] / H[2, 2] for H in Hs], axis=0)
    s = max(np.linalg.norm(c), 1.0)
    Nm = np.array([[1 / s, 0, -c[0] / s], [0, 1 / s, -c[1] / s], [0, 0, 1]])

    def v(H, i, j):
        return np.array([H[0, i] * H[0, j], H[0, i] * H[1, j] + H[1, i] * H[0, j], H[1, i] * H[1, j],
                         H[2, i] * H[0, j] + H[0, i] * H[2, j], H[2, i] * H[1, j] + H[1, i] * H[2, j],
                         H[2, i] * H[2, j]])

    rows = []
    for H in Hs:
        Hn = Nm @ H
        Hn = Hn / np.linalg.norm(Hn[:, 0])
        rows.append(v(Hn, 0, 1))
        rows.append(v(Hn, 0, 0) - v(Hn, 1, 1))
    rows.append([0, 1, 0, 0, 0, 0])  # zero skew
    _, _, Vt = np.linalg.svd(np.array(rows))
    b = Vt[-1]
    B = np.array([[b[0], b[1], b[3]], [b[1], b[2], b[4]], [b[3], b[4], b[5]]])
    if B[0, 0] < 0:
        B = -B
    try:
        L = np.linalg.cholesky(B)
    except np.linalg.LinAlgError:
        raise EstimationError("degenerate views: Zhang's closed form has no positive-definite solution") from None
    Kn = np.linalg.inv(L.T)
    Kn = Kn / Kn[2, 2]
    K = np.linalg.inv(Nm) @ Kn
    K = K / K[2, 2]
    K[0, 1] = 0.0
    K[1, 0] = K[2, 0] = K[2, 1] = 0.0
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise EstimationError("degenerate views: Zhang's closed form gave a non-positive focal length")
    return K


def pose_from_homography(K, H):
    """Pose (rvec, tvec) of a plane at z = 0 from its homography H = K [r1 r2 t] (nearest rotation)."""
    A = np.linalg.solve(K, H)
    lam = 2.0 / (np.linalg.norm(A[:, 0]) + np.linalg.norm(A[:, 1]))
    if A[2, 2] * lam < 0:  # the board must be in front of the camera
        lam = -lam
    r1, r2, t = A[:, 0] * lam, A[:, 1] * lam, A[:, 2] * lam
    R = np.column_stack([r1, r2, np.cross(r1, r2)])
    U, _, Vt = np.linalg.svd(R)
    R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    return cv2.Rodrigues(R)[0].ravel(), t


def refine_pinhole(q_ideal_views, p_board, K0, rvecs0, tvecs0, *, max_iter=50, ftol=1e-12, xtol=1e-12):
    """ML refinement of (fx, fy, cx, cy) and every pose on ideal pixels (zero skew), by lenscal.estimation.lm.

    Returns ``(PinholeResult, LMResult)``.
    """
    from .lm import BlockJacobian, levenberg_marquardt
    p_board = np.asarray(p_board, float)
    masks = [np.all(np.isfinite(q), 1) for q in q_ideal_views]
    obs = [np.asarray(q, float)[m] for q, m in zip(q_ideal_views, masks)]
    p_all = np.concatenate([p_board[m] for m in masks])
    V = len(obs)
    counts = np.array([len(o) for o in obs])
    starts = np.concatenate([[0], np.cumsum(counts)])
    q_all = np.concatenate(obs).ravel()

    def unpack(x):
        K = np.array([[x[0], 0, x[2]], [0, x[1], x[3]], [0, 0, 1.0]])
        return K, x[4:].reshape(V, 6)

    def residual(x, jac):
        K, poses = unpack(x)
        q, dpose, dk = project_views(p_all, starts, K, poses[:, :3], poses[:, 3:], jacobian=jac)
        r = q.ravel() - q_all
        if not jac:
            return r
        return r, BlockJacobian(dk.reshape(-1, 4), dpose.reshape(-1, 6), 2 * starts)

    x0 = np.concatenate([[K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2]],
                         np.column_stack([rvecs0, tvecs0]).ravel()])
    res = levenberg_marquardt(residual, x0, max_iter=max_iter, ftol=ftol, xtol=xtol)
    K, poses = unpack(res.x)
    rms = float(np.sqrt(2 * res.cost / max(counts.sum(), 1)))
    return PinholeResult(K, poses[:, :3].copy(), poses[:, 3:].copy(), rms), res


def calibrate_from_homographies(q_ideal_views, p_board, homographies, image_size, *, max_iter=50):
    """Zhang's method on ideal pixels, started from known homographies (None: the linear DLT ones of
    the ideal corners, :func:`fit_homographies_dlt`): closed form, poses, then :func:`refine_pinhole`
    (``max_iter`` LM iterations; 0 = the closed form only, e.g. as the start of a refinement).
    Falls back to :func:`calibrate_pinhole` (OpenCV) if the closed form is degenerate."""
    try:
        if homographies is None:
            homographies = fit_homographies_dlt(np.asarray(p_board, float)[:, :2], np.stack(q_ideal_views))
        K0 = zhang_closed_form(homographies)
        poses = [pose_from_homography(K0, H) for H in homographies]
    except EstimationError:
        return calibrate_pinhole(q_ideal_views, p_board, image_size)
    rv = np.array([p[0] for p in poses])
    tv = np.array([p[1] for p in poses])
    if max_iter == 0:  # the closed form only: its RMS on the ideal corners, no LM set-up
        d2 = [np.sum((project(p_board, K0, rv[j], tv[j]) - np.asarray(q, float)) ** 2, 1)
              for j, q in enumerate(q_ideal_views)]
        d2 = np.concatenate(d2)
        rms = float(np.sqrt(np.mean(d2[np.isfinite(d2)]))) if np.isfinite(d2).any() else float("nan")
        return PinholeResult(K0, rv, tv, rms)
    result, lm = refine_pinhole(q_ideal_views, p_board, K0, rv, tv, max_iter=max_iter)
    return result
