"""Arrow-shaped normal matrices: a few global unknowns coupled to many small blocks (a
calibration's views), stored by their blocks so that memory and work grow with the number of
views, not with its square.

``A = [[G, C_1 .. C_V], [C_1^T, D_1], ..., [C_V^T, D_V]]``: ``G`` (ng, ng) the global unknowns
(intrinsics, distortion), ``C_j`` (ng, b) their coupling to block j, ``D_j`` (b, b) block j's own
unknowns (a view's pose or homography); blocks do not couple to each other. 750 views of 6 pose
unknowns make a dense 4510-square matrix (160 MB); its blocks take 0.4 MB.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg

__all__ = ["ArrowNormal"]


class ArrowNormal:
    """A symmetric arrow-shaped matrix by its blocks (see the module docstring): what the
    Levenberg-Marquardt needs (diagonal, damping, solve) and what the covariance needs (the
    Schur complement onto the global unknowns, the first ``ng`` columns of the inverse)."""

    def __init__(self, G, C, D):
        self.G = np.asarray(G, float)          # (ng, ng)
        self.C = np.asarray(C, float)          # (V, ng, b)
        self.D = np.asarray(D, float)          # (V, b, b)
        self.ng, self.block, self.V = self.G.shape[0], self.D.shape[1], self.D.shape[0]

    @classmethod
    def from_dense(cls, A, ng, block) -> "ArrowNormal":
        """The blocks of a dense arrow-shaped ``A`` (entries outside them are ignored)."""
        V = (len(A) - ng) // block
        at = ng + block * np.arange(V)[:, None] + np.arange(block)
        return cls(A[:ng, :ng], A[:ng, ng:].reshape(ng, V, block).transpose(1, 0, 2), A[at[:, :, None], at[:, None, :]])

    @property
    def shape(self):
        n = self.ng + self.block * self.V
        return (n, n)

    def __len__(self):
        return self.shape[0]

    def toarray(self) -> np.ndarray:
        """The dense matrix (tests, small problems)."""
        ng, b, V = self.ng, self.block, self.V
        A = np.zeros(self.shape)
        A[:ng, :ng] = self.G
        A[:ng, ng:] = self.C.transpose(1, 0, 2).reshape(ng, V * b)
        A[ng:, :ng] = A[:ng, ng:].T
        at = ng + b * np.arange(V)[:, None] + np.arange(b)
        A[at[:, :, None], at[:, None, :]] = self.D
        return A

    def __array__(self, dtype=None, copy=None):
        A = self.toarray()
        return A if dtype is None else A.astype(dtype)

    def diagonal(self) -> np.ndarray:
        return np.concatenate([np.diag(self.G), np.diagonal(self.D, axis1=1, axis2=2).ravel()])

    def damped(self, d) -> "ArrowNormal":
        """``A + diag(d)`` (the coupling blocks shared, not copied)."""
        d = np.asarray(d, float)
        G = self.G + np.diag(d[:self.ng])
        D = self.D.copy()
        idx = np.arange(self.block)
        D[:, idx, idx] += d[self.ng:].reshape(self.V, self.block)
        return ArrowNormal(G, self.C, D)

    def __matmul__(self, x):
        x = np.asarray(x, float)
        xg, xl = x[:self.ng], x[self.ng:].reshape(self.V, self.block)
        top = self.G @ xg + np.einsum("vgk,vk->g", self.C, xl)
        low = np.einsum("vgk,g->vk", self.C, xg) + np.einsum("vkl,vl->vk", self.D, xl)
        return np.concatenate([top, low.ravel()])

    def add_rows(self, E, g, r, w=None) -> None:
        """Add dense rows ``E`` (k, n) with residuals ``r`` and weights ``w`` (or None) to ``(A,
        g)`` in place, as :func:`lenscal.estimation.lm.add_dense_rows`; the rows must touch the
        global unknowns only (priors, barriers, penalties), else ValueError."""
        if E is None or not len(E):
            return
        if np.any(E[:, self.ng:] != 0):
            raise ValueError("rows touching a block's unknowns do not keep the arrow shape")
        Eg = E[:, :self.ng]
        Ew = Eg.T if w is None else Eg.T * w
        self.G = self.G + Ew @ Eg
        g[:self.ng] += Ew @ r

    def _eliminate(self, rhs_blocks):
        """``D_j^-1 [C_j^T | rhs_j]`` per block (V, b, ng + k); LinAlgError when a block is singular."""
        return np.linalg.solve(self.D, np.concatenate([self.C.transpose(0, 2, 1), rhs_blocks], axis=2))

    def _reduced(self, pseudo=False):
        """``(Y, S)``: ``Y_j = D_j^-1 C_j^T`` (V, b, ng) and the Schur complement ``S = G - sum_j
        C_j Y_j`` (ng, ng); a singular block raises LinAlgError, or is pseudo-inverted with
        ``pseudo``."""
        Ct = self.C.transpose(0, 2, 1)
        try:
            Y = np.linalg.solve(self.D, Ct)
        except np.linalg.LinAlgError:
            if not pseudo:
                raise
            Y = np.linalg.pinv(self.D) @ Ct
        return Y, self.G - np.einsum("vgk,vkh->gh", self.C, Y)

    def schur(self) -> np.ndarray:
        """``S = G - sum_j C_j D_j^-1 C_j^T`` (ng, ng): the blocks' unknowns eliminated (a singular
        block by its pseudo-inverse)."""
        return self._reduced(pseudo=True)[1]

    def solve(self, b):
        """``A x = b`` through the Schur complement (Cholesky); None when singular."""
        b = np.asarray(b, float)
        bl = b[self.ng:].reshape(self.V, self.block)
        try:
            X = self._eliminate(bl[:, :, None])
            S = self.G - np.einsum("vgk,vkh->gh", self.C, X[:, :, :self.ng])
            rhs = b[:self.ng] - np.einsum("vgk,vk->g", self.C, X[:, :, self.ng])
            xg = scipy.linalg.cho_solve(scipy.linalg.cho_factor(S, check_finite=False), rhs, check_finite=False)
        except (np.linalg.LinAlgError, ValueError):
            return None
        xl = X[:, :, self.ng] - np.einsum("vkg,g->vk", X[:, :, :self.ng], xg)
        x = np.concatenate([xg, xl.ravel()])
        return x if np.all(np.isfinite(x)) else None

    def inverse_columns(self) -> np.ndarray | None:
        """The first ``ng`` columns of ``A^-1`` (n, ng): ``[S^-1; -D^-1 C^T S^-1]``; None when
        singular."""
        try:
            Y, S = self._reduced()
            Si = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            return None
        X = np.concatenate([Si, -(Y @ Si).reshape(self.V * self.block, self.ng)])
        return X if np.all(np.isfinite(X)) else None
