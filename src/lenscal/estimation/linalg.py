"""Small dense linear algebra shared by the models and the estimators: closed-form 2x2 stacks and
an accurate linear least-squares solve for the closed-form starts (eq. 15 and its kin)."""
from __future__ import annotations

import numpy as np
import scipy.linalg

__all__ = ["inv2x2", "stack2x2", "least_squares"]


def inv2x2(A):
    """Inverses of a stack of 2x2 matrices (N, 2, 2), in closed form."""
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    out = np.empty_like(A)
    out[:, 0, 0] = A[:, 1, 1] / det
    out[:, 0, 1] = -A[:, 0, 1] / det
    out[:, 1, 0] = -A[:, 1, 0] / det
    out[:, 1, 1] = A[:, 0, 0] / det
    return out


def stack2x2(entries):
    """(N, 2, 2) matrices from their four entries ``(a, b, c, d)`` of ``[[a, b], [c, d]]``, each (N,)."""
    a, b, c, d = entries
    M = np.empty((len(a), 2, 2))
    M[:, 0, 0], M[:, 0, 1], M[:, 1, 0], M[:, 1, 1] = a, b, c, d
    return M


def least_squares(A_parts, b_parts):
    """``argmin |A k - b|`` for ``A``, ``b`` given as row blocks (lists of (n_i, P) and (n_i,)):
    normal equations on equilibrated columns plus one step of iterative refinement (as accurate
    as a QR solve while cond(A) is far below 1e8; the closed forms here are ~1e2-1e4, at most
    1.5e2 on hmldc's designs). Ill-conditioned or rank-deficient designs (a Cholesky pivot ratio
    below 1e-5, i.e. cond(A) above ~1e5, or no factor at all) go to an SVD least-squares solve
    on the same equilibrated columns (minimum-norm where rank-deficient)."""
    P = A_parts[0].shape[1]
    N = sum(A.T @ A for A in A_parts)
    d = np.sqrt(np.maximum(np.diag(N), 1e-300))
    Ns = N / np.outer(d, d)
    try:
        c = scipy.linalg.cho_factor(Ns, check_finite=False)
        piv = np.abs(np.diag(c[0]))
        ok = piv.min() > 1e-5 * piv.max()
    except np.linalg.LinAlgError:
        ok = False
    if not ok:
        A, b = np.vstack(A_parts) / d, np.concatenate(b_parts)
        return np.linalg.lstsq(A, b, rcond=None)[0] / d
    k = np.zeros(P)
    for _ in range(2):  # the solve, then one refinement on the residual
        g = sum(A.T @ (b - A @ k) for A, b in zip(A_parts, b_parts))
        k = k + scipy.linalg.cho_solve(c, g / d, check_finite=False) / d
    return k
