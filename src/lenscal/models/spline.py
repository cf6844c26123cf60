"""A smooth residual field on top of a parametric model: ``U(q) = U_base(q) + S F(q)``.

``U_base`` is a fitted undistort-direction family (polynomial, rational or fisheye) whose
coefficients are part of the configuration (held fixed: the field is a correction on top of the
best parametric model); its centre is this model's centre (``u0``, ``v0``, free). ``F`` is a
tensor cubic B-spline displacement over the image, two components, on a uniform grid of
``cells = (nx, ny)`` cells over ``domain = (u_min, v_min, u_max, v_max)`` px, so
``(nx + 3) (ny + 3)`` coefficients per component (dimensionless, in units of the scale ``S``:
``S F`` is px). Beyond the domain the field continues along its tangent at the border (linear).

:meth:`SplineModel.penalty_rows` are the extra residual rows every fit adds: second differences
of the coefficients (along u, along v and mixed; weight ``smooth``), so that cells without data
extrapolate smoothly, and the gauge: the field's affine part (mean and linear trend of the
coefficients, per component), which the focal lengths, principal point and poses absorb, held at
zero.
"""
from __future__ import annotations

import numpy as np

from .._checks import check_points
from ..errors import InputError
from ._component import XYAssembledModel
from .base import DistortionModel

__all__ = ["SplineModel", "bspline_weights", "BASES"]

BASES = ("polynomial", "rational", "fisheye")
GAUGE_WEIGHT = 1e3  # per px of S: the affine part of the field is held at zero, to ~1e-6 of S


def bspline_weights(t, n):
    """Uniform cubic B-spline on ``n`` cells, ``t`` (any shape) in cell units (0..n): first basis
    index ``k`` (int, ``t``'s shape), the 4 weights ``w`` and ``dw/dt`` (4,) + shape (basis
    ``k..k+3``). Basis ``i`` is centred at ``t = i - 1``. Outside 0..n each basis continues along
    its tangent at the end (the field linear beyond the image: no fold from a cubic's growth)."""
    tc = np.clip(t, 0.0, float(n))  # NaN stays NaN
    k = np.clip(np.floor(np.where(np.isfinite(tc), tc, 0.0)), 0, n - 1).astype(np.intp)
    s = tc - k
    s2, s3, m = s * s, s * s * s, 1.0 - s
    w = np.stack([m * m * m / 6, (3 * s3 - 6 * s2 + 4) / 6, (-3 * s3 + 3 * s2 + 3 * s + 1) / 6, s3 / 6])
    dw = np.stack([-0.5 * m * m, 1.5 * s2 - 2 * s, -1.5 * s2 + s + 0.5, 0.5 * s2])
    beyond = t - tc
    if np.any(beyond != 0):
        w = w + dw * np.where(np.isfinite(beyond), beyond, 0.0)
    return k, w, dw


def _difference_rows(nu, nv):
    """Second differences of a (nv, nu) coefficient grid (row-major): along u, along v, and the
    mixed one (times sqrt 2, so the three sum to the thin-plate energy), as a (k, nu nv) matrix."""
    idx = np.arange(nu * nv).reshape(nv, nu)
    rows = []
    for a, b, c, f in ((idx[:, :-2], idx[:, 1:-1], idx[:, 2:], None), (idx[:-2], idx[1:-1], idx[2:], None),
                       (idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:])):
        a, b, c = a.ravel(), b.ravel(), c.ravel()
        D = np.zeros((a.size, nu * nv))
        r = np.arange(a.size)
        if f is None:
            D[r, a], D[r, b], D[r, c] = 1.0, -2.0, 1.0
        else:
            s = np.sqrt(2.0)
            D[r, a], D[r, b], D[r, c], D[r, f.ravel()] = s, -s, -s, s
        rows.append(D)
    return np.vstack(rows)


CLOSED_FORM_POINTS = 100_000  # the closed form's basis weights of this many points at a time (13 MB)


class SplineModel(XYAssembledModel):
    """Parametric base + tensor cubic B-spline residual field, closed form distorted -> ideal.

    Options: ``base`` (family name), ``base_config`` (its options), ``base_coeffs`` (its fitted
    coefficients, held fixed), ``cells`` (nx, ny), ``domain`` (u_min, v_min, u_max, v_max) px,
    ``smooth`` (weight of the second-difference penalty, per px of S), ``free_base`` (the base's
    coefficients are parameters too, ``base_<name>`` first; what cross-validation refits).
    Parameters: ``du_i_j``, ``dv_i_j`` (field coefficients, i along u, j along v), then the centre.
    """

    name = "spline"
    closed_form = "undistort"
    zero_is_identity = False  # zero coefficients are the base model

    @classmethod
    def _check_config(cls, base="polynomial", base_config=None, base_coeffs=None, cells=(8, 6), domain=None,
                      smooth=1.0, free_base=False):
        from . import make_model
        if base not in BASES:
            raise InputError(f"spline model option `base` must be one of {', '.join(BASES)}, got {base!r}")
        if base_config is not None and not isinstance(base_config, dict):
            raise InputError("spline model option `base_config` must be an object")
        probe = make_model(base, centre=(0.0, 0.0), scale=1.0, coeffs=base_coeffs, **(base_config or {}))
        try:
            nx, ny = (int(v) for v in cells)
            ok = all(not isinstance(v, bool) and float(v) == int(v) for v in cells)
        except (TypeError, ValueError):
            ok = False
        if not ok or not (1 <= nx <= 40 and 1 <= ny <= 40):
            raise InputError(f"spline model option `cells` must be two integers 1..40, got {cells!r}")
        try:
            dom = [float(v) for v in domain]
        except (TypeError, ValueError):
            dom = []
        if len(dom) != 4 or not np.all(np.isfinite(dom)) or dom[2] <= dom[0] or dom[3] <= dom[1]:
            raise InputError(f"spline model option `domain` must be (u_min, v_min, u_max, v_max) px, got {domain!r}")
        try:
            smooth = float(smooth)
        except (TypeError, ValueError):
            smooth = -1.0
        if not (np.isfinite(smooth) and smooth >= 0):
            raise InputError(f"spline model option `smooth` must be a number >= 0, got {smooth!r}")
        if not isinstance(free_base, bool):
            raise InputError(f"spline model option `free_base` must be true or false, got {free_base!r}")
        out = {"base": base, "base_config": dict(probe.config), "base_coeffs": [float(v) for v in probe.coeffs],
               "cells": [nx, ny], "domain": dom, "smooth": smooth}
        if free_base:
            out["free_base"] = True
        return out

    @property
    def shape(self) -> tuple[int, int]:
        """Coefficients per component along (u, v)."""
        nx, ny = self.config["cells"]
        return nx + 3, ny + 3

    @property
    def n_base(self) -> int:
        """Base coefficients among the parameters (``free_base``: all of them, first; else 0)."""
        return len(self.config["base_coeffs"]) if self.config.get("free_base") else 0

    @property
    def param_names(self):
        nu, nv = self.shape
        head = ()
        if self.n_base:
            from . import make_model
            c = self.config
            head = tuple("base_" + n for n in make_model(c["base"], centre=(0.0, 0.0), scale=1.0,
                                                         **c["base_config"]).param_names)
        return head + tuple(f"{c}_{i}_{j}" for c in ("du", "dv") for j in range(nv) for i in range(nu))

    @property
    def field_coeffs(self) -> np.ndarray:
        """The field's coefficients (2, nu nv): du then dv."""
        return self.coeffs[self.n_base:].reshape(2, -1)

    @property
    def base_model(self) -> DistortionModel:
        """The parametric base with this model's centre and scale."""
        if getattr(self, "_base", None) is None:
            from . import make_model
            c = self.config
            coeffs = self.coeffs[:self.n_base] if self.n_base else c["base_coeffs"]
            self._base = make_model(c["base"], centre=self.centre, scale=self.scale, coeffs=coeffs, **c["base_config"])
        return self._base

    @classmethod
    def on(cls, base: DistortionModel, image_size, cells=(8, 6), smooth=1.0, coeffs=None) -> "SplineModel":
        """A field (zero by default) over the whole image ``image_size`` (w, h) on top of ``base``."""
        w, h = image_size
        return cls(coeffs, centre=base.centre, scale=base.scale, base=base.name, base_config=dict(base.config),
                   base_coeffs=list(base.coeffs), cells=cells, domain=(0.0, 0.0, w - 1.0, h - 1.0), smooth=smooth)

    def __repr__(self):
        b = ", ".join(f"{k}={v:.6g}" for k, v in self.base_model.params().items())
        nx, ny = self.config["cells"]
        k0 = self.param_names[0]
        return (f"SplineModel({self.config['base']} base {b}; field {nx}x{ny} cells, {len(self.param_names)} "
                f"coefficients ({k0}={self.coeffs[0]:.6g}, ..., max |coeff| {np.max(np.abs(self.coeffs)):.3g}); "
                f"centre=({self.centre[0]:.3f}, {self.centre[1]:.3f}), scale=({self.scale[0]:g}, {self.scale[1]:g}))")

    # -- the field ------------------------------------------------------------------------
    def _cell_weights(self, qx, qy):
        """Each pixel's cell and its 4 x 4 basis weights: ``first`` (N,) the cell's first basis index
        (its functions are ``first + _local_offsets()``), ``W`` (N, 4 v, 4 u), and for derivatives the 1-D
        weights' slopes ``(wu, dwu / hu, wv, dwv / hv)`` (each (4, N), per px)."""
        nx, ny = self.config["cells"]
        u0, v0, u1, v1 = self.config["domain"]
        hu, hv = (u1 - u0) / nx, (v1 - v0) / ny
        ku, wu, dwu = bspline_weights((np.ravel(np.asarray(qx, float)) - u0) / hu, nx)
        kv, wv, dwv = bspline_weights((np.ravel(np.asarray(qy, float)) - v0) / hv, ny)
        W = wv.T[:, :, None] * wu.T[:, None, :]
        return kv * self.shape[0] + ku, W, (wu, dwu / hu, wv, dwv / hv)

    def _local_offsets(self):
        """(4 v, 4 u) offsets of a cell's 16 basis functions from its first one."""
        four = np.arange(4)
        return four[:, None] * self.shape[0] + four[None, :]

    def field_xy(self, qx, qy, level, values=True):
        """``S F`` at pixels ``qx``, ``qy`` (one shape ``s``): ``(Fx, Fy)`` px (None with
        ``values=False``), ``(dFx/du, dFx/dv, dFy/du, dFy/dv)`` (level >= 1) and the basis
        (nu nv,) + ``s`` (level 2: d(S_i F_i)/d coeff_i = S_i basis)."""
        nu, nv = self.shape
        shape = np.shape(qx)
        first, W, (wu, dwu, wv, dwv) = self._cell_weights(qx, qy)
        idx = first[:, None, None] + self._local_offsets()  # (N, 4 v, 4 u)
        S = self.scale
        C = self.field_coeffs
        F = dF = B = None
        if values or level >= 1:
            Cx, Cy = C[0][idx], C[1][idx]
        if values:
            F = (S[0] * np.einsum("nij,nij->n", Cx, W).reshape(shape), S[1] * np.einsum("nij,nij->n", Cy, W).reshape(shape))
        if level >= 1:
            Wu = wv.T[:, :, None] * dwu.T[:, None, :]
            Wv = dwv.T[:, :, None] * wu.T[:, None, :]
            dF = tuple((s * np.einsum("nij,nij->n", Cc, Wd)).reshape(shape)
                       for s, Cc in ((S[0], Cx), (S[1], Cy)) for Wd in (Wu, Wv))
        if level >= 2:
            n = len(first)
            B = np.zeros((nu * nv, n))
            B[idx.reshape(n, 16).T, np.arange(n)] = W.reshape(n, 16).T
            B = B.reshape((nu * nv,) + shape)
        return F, dF, B

    # -- the closed form (pixels) ------------------------------------------------------------
    def forward_xy(self, qx, qy, level, values=True):
        """As :meth:`DistortionModel.forward_xy`: the base's map plus the field; the centre
        moves the base only (the field is fixed in the image)."""
        qx = np.asarray(qx, dtype=float)
        qy = np.asarray(qy, dtype=float)
        bo, bq, bt = self.base_model.forward_xy(qx, qy, min(level, 2), values)
        F, dF, B = self.field_xy(qx, qy, level, values)
        out = None if not values else (bo[0] + F[0], bo[1] + F[1])
        if level < 1:
            return out, None, None
        dq = tuple(a + b for a, b in zip(bq, dF))
        if level < 2:
            return out, dq, None
        m, nb = B.shape[0], self.n_base
        P = nb + 2 * m
        dt = np.zeros((2, P + 2) + qx.shape)
        S = self.scale
        np.multiply(B, S[0], out=dt[0, nb:nb + m])
        np.multiply(B, S[1], out=dt[1, nb + m:P])
        dt[:, P:] = bt[:, -2:]
        if nb:
            dt[:, :nb] = bt[:, :nb]
        return out, dq, dt


    def inverse_info(self, target, q0=None, **kw):
        """The distort direction by Newton (:func:`lenscal.models.base.invert`), started from the
        base's own inverse (the field is small next to a wide lens's distortion)."""
        if q0 is None:
            target = check_points(target, "target")
            q0 = self.base_model.distort(target)
            bad = ~np.all(np.isfinite(q0), axis=1)
            q0[bad] = target[bad]
        return super().inverse_info(target, q0, **kw)

    def _g(self, x, level=2):
        """The contract's normalised form, from :meth:`forward` (``q = c + S x``)."""
        S, c = self.scale, self.centre
        q = c + S * np.asarray(x, float)
        if level < 1:
            return (self.forward(q) - c) / S, None, None
        out, dq, dt = self.forward(q, jacobians=True)
        dg_dx = dq * (S[None, None, :] / S[None, :, None])
        return (out - c) / S, dg_dx, (dt[:, :, :-2] / S[None, :, None] if level >= 2 else None)

    # -- penalty and start -----------------------------------------------------------------
    def penalty_rows(self):
        """Extra residual rows of every fit: ``(r (k,) px, E = dr/dtheta (k, P + 2))``, the
        smoothness (``smooth`` S D c, second differences) and the gauge (the affine part of each
        component's coefficients, ``GAUGE_WEIGHT`` S, held at zero)."""
        E = self.penalty_matrix()
        return E @ self.theta, E

    def penalty_matrix(self):
        """The linear map of :meth:`penalty_rows`: (k, P + 2), zero on the centre."""
        if getattr(self, "_pen", None) is None:
            nu, nv = self.shape
            m = nu * nv
            D = _difference_rows(nu, nv) * self.config["smooth"]
            gu, gv = np.meshgrid((np.arange(nu) - (nu - 1) / 2) / nu, (np.arange(nv) - (nv - 1) / 2) / nv)
            G = np.stack([np.ones(m), gu.ravel(), gv.ravel()])
            G = GAUGE_WEIGHT * G / np.linalg.norm(G, axis=1, keepdims=True)
            blocks = []
            for k in range(2):
                for M in (D, G):
                    R = np.zeros((len(M), self.n_base + 2 * m + 2))
                    R[:, self.n_base + k * m:self.n_base + (k + 1) * m] = M * self.scale[k]
                    blocks.append(R)
            self._pen = np.vstack(blocks)
        return self._pen

    def basis_products(self, qx, qy, rhs):
        """``B B^T`` (m, m) and ``rhs^T B^T`` (2, m) of the field's basis ``B`` (m, n) at the pixels
        ``qx``, ``qy`` (n,), ``rhs`` (n, 2), from the basis's sparsity: each point weighs the
        4 x 4 functions of its cell, so ``B B^T`` is a sum of one 16 x 16 product per cell."""
        first, W, _ = self._cell_weights(qx, qy)
        n = len(first)
        W = W.reshape(n, 16)
        local = self._local_offsets().ravel()  # (16,) offsets in a cell
        m = self.shape[0] * self.shape[1]
        BB, Br = np.zeros((m, m)), np.zeros((2, m))
        order = np.argsort(first, kind="stable")
        W, rhs = W[order], np.asarray(rhs, float)[order]
        cells, begin = np.unique(first[order], return_index=True)
        for cell, a, b in zip(cells, begin, np.append(begin[1:], n)):  # a loop over cells, not points
            Wc = W[a:b]
            ids = cell + local
            BB[np.ix_(ids, ids)] += Wc.T @ Wc
            Br[:, ids] += rhs[a:b].T @ Wc
        return BB, Br

    def closed_form_coeffs(self, x_in, x_out):
        """Penalised linear least squares of the field on normalised pairs (the base and centre
        kept): ``S (x_out - g_base(x_in)) = S F(q_in)`` with :meth:`penalty_rows`, by its normal
        equations (from the basis's sparsity: :meth:`basis_products`)."""
        S, c = self.scale, self.centre
        if self.n_base:
            raise NotImplementedError("the closed form fits the field on a fixed base (free_base false)")
        q_in = c + S * np.asarray(x_in, float)
        target = c + S * np.asarray(x_out, float)
        m = self.shape[0] * self.shape[1]
        BB, Br = np.zeros((m, m)), np.zeros((2, m))
        for i in range(0, len(q_in), CLOSED_FORM_POINTS):  # a chunk of points at a time: bounded memory
            q = q_in[i:i + CLOSED_FORM_POINTS]
            parts = self.basis_products(q[:, 0], q[:, 1], target[i:i + CLOSED_FORM_POINTS] - self.base_model.forward(q))
            BB += parts[0]
            Br += parts[1]
        A = self.penalty_matrix()[:, :2 * m]
        N = A.T @ A
        g = np.zeros(2 * m)
        for k in range(2):
            N[k * m:(k + 1) * m, k * m:(k + 1) * m] += S[k] ** 2 * BB
            g[k * m:(k + 1) * m] += S[k] * Br[k]
        return np.linalg.solve(N, g)  # the penalty's gauge and smoothness rows make N positive definite
