"""The contract every distortion model keeps, and the shared Newton solver for its iterative
direction. The families themselves live in their own modules (see :mod:`lenscal.models`).

Every model maps pixels to pixels and has the form ``q_out = c + S * g((q_in - c) / S)`` where
``c = (u0, v0)`` is the model's centre and ``S = (sx, sy)`` its normalisation scale in pixels, so
that the coefficients are dimensionless. Each model is closed form in one direction
(``closed_form``); the other direction is the shared damped Newton solver :func:`invert`, which
reports points that did not converge (they come back NaN from :meth:`DistortionModel.distort` /
:meth:`DistortionModel.undistort`; use the ``*_info`` methods to see why).

Parameter vector ``theta`` = the model's coefficients followed by the centre ``(u0, v0)``.
Jacobians are shaped ``(N, 2, k)``: dependent axes first.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .._checks import check_pair, check_points
from ..errors import InputError
from ..estimation.linalg import inv2x2, least_squares

__all__ = ["DistortionModel", "invert", "InverseResult"]


@dataclass(frozen=True)
class InverseResult:
    """Outcome of :func:`invert`: ``q`` (N, 2; NaN where not converged), per-point ``converged``,
    ``iterations`` used, ``max_error`` = largest |forward(q) - target| px over converged points."""

    q: np.ndarray
    converged: np.ndarray
    iterations: int
    max_error: float

    @property
    def success(self) -> bool:
        return bool(self.converged.all())


def _orientation_preserving(J):
    """Mask of 2x2 Jacobians with det > 0 and trace > 0 (both eigenvalues in the right half-plane),
    as the map is on its valid domain around the centre; beyond a fold of the model it is not."""
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    return (det > 0) & (J[:, 0, 0] + J[:, 1, 1] > 0)


def _finite_rows(a):
    """Mask of the rows of ``a`` (N, 2) with both entries finite."""
    return np.isfinite(a[:, 0]) & np.isfinite(a[:, 1])


# the relaxed convergence test's ceiling, relative to the target's norm (px/px, from pixel (0, 0)):
# next to a pole of ``forward`` (a fisheye's 90 degrees) the stretch is astronomic and the
# residual/stretch test holds far from the root; a residual this small against the target means a
# converged point (near a pole the target is far from the image, so the origin does not matter; away
# from one the stretch, not this cap, sets the test)
RELATIVE_TOL = 1e-7


def invert(forward, target, q0=None, *, tol=1e-10, max_iter=60) -> InverseResult:
    """Solve ``forward(q) = target`` per point by damped Newton.

    ``forward(q)`` returns ``(value (N,2), d_value_dq (N,2,2))``. Each point takes the full Newton
    step when it lowers its residual, else the step is quartered (up to 15 times, down to 2^-30 of
    the Newton step; each try is one evaluation on the points that need it); a point whose
    residual cannot be lowered is given up. A point converges when its residual is below ``tol``
    pixels (times the stretch of ``forward`` over 10 where it exceeds 10, but at most
    :data:`RELATIVE_TOL` of the target's norm) at a root where ``forward`` preserves orientation
    (det and trace of its Jacobian > 0; a root beyond a fold of a distortion model is spurious);
    the others are reported (``converged`` False, NaN), never silently returned.
    """
    t = np.asarray(target, dtype=float)
    q = t.copy() if q0 is None else np.array(q0, dtype=float)
    start_ok = _finite_rows(q)
    q[~start_ok] = t[~start_ok]
    conv = np.zeros(len(t), bool)
    idx = np.flatnonzero(_finite_rows(t) & _finite_rows(q))
    it = 0
    # the active points' own arrays (indices into ``t``, iterate, target, residual, its norm,
    # Jacobian), compacted as points converge or are given up; ``q`` is written on convergence
    qa, ta = q.take(idx, axis=0), t.take(idx, axis=0)
    if idx.size:
        f, J = forward(qa)
        r = f - ta
        err = np.hypot(r[:, 0], r[:, 1])
        while idx.size:
            # converged: the residual below tol, relaxed where forward stretches by more than 10x
            # (near a fisheye's 90 degrees dF/dq reaches 1e5: there the residual cannot reach tol in
            # floating point, while the point itself is within tol / 10 of the root), but never
            # beyond RELATIVE_TOL of the target: next to a pole the linearisation says nothing
            a, b, c, d = J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1]
            stretch = np.maximum(np.maximum(np.abs(a), np.abs(b)), np.maximum(np.abs(c), np.abs(d)))
            relaxed = np.minimum(tol * stretch / 10, RELATIVE_TOL * np.hypot(ta[:, 0], ta[:, 1]))
            done = err < np.maximum(tol, relaxed)
            if done.any():
                # a root where forward is not orientation-preserving lies beyond a fold: not a solution
                conv[idx[done & _orientation_preserving(J)]] = True
                di = np.flatnonzero(done)
                q[idx.take(di)] = qa.take(di, axis=0)
                keep = np.flatnonzero(~done)
                idx, qa, ta, r, err, J = (x.take(keep, axis=0) for x in (idx, qa, ta, r, err, J))
                if not idx.size:
                    break
                a, b, c, d = J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1]
            if it == max_iter:
                break
            it += 1
            # the Newton step J^-1 r in closed form (0 where J is singular or not finite)
            det = a * d - b * c
            step = np.empty_like(r)
            step[:, 0] = (d * r[:, 0] - b * r[:, 1]) / det
            step[:, 1] = (a * r[:, 1] - c * r[:, 0]) / det
            step[~_finite_rows(step)] = 0.0
            cand = qa - step
            fc, Jc = forward(cand)
            rc = fc - ta
            ec = np.hypot(rc[:, 0], rc[:, 1])
            worse = ~(ec < err)
            for h in range(1, 16):
                if not worse.any():
                    break
                w = np.flatnonzero(worse)
                cand[w] = qa[w] - 0.25 ** h * step[w]
                fw, Jw = forward(cand[w])
                rc[w] = fw - ta[w]
                Jc[w] = Jw
                ec[w] = np.hypot(rc[w, 0], rc[w, 1])
                worse[w] = ~(ec[w] < err[w])
            if worse.any():  # points that could not decrease are given up (not converged)
                ok = np.flatnonzero(~worse)
                idx, qa, ta, r, err, J = (x.take(ok, axis=0) for x in (idx, cand, ta, rc, ec, Jc))
            else:
                qa, r, err, J = cand, rc, ec, Jc
    out = q
    out[~conv] = np.nan
    if conv.any():
        fv, _ = forward(out[conv])
        max_err = float(np.max(np.hypot(*(fv - t[conv]).T)))
    else:
        max_err = float("nan")
    return InverseResult(out, conv, it, max_err)


class DistortionModel:
    """Base class: a pixel-to-pixel distortion map ``q_out = c + S g((q_in - c)/S)``.

    Subclasses set ``name``, ``closed_form`` ("undistort" or "distort"), define ``param_names``
    from their configuration and implement :meth:`_g` (value and Jacobians of ``g`` in normalised
    coordinates).
    """

    name: ClassVar[str] = ""
    closed_form: ClassVar[str] = ""
    zero_is_identity: ClassVar[bool] = True  # zero coefficients map every pixel to itself

    def __init__(self, coeffs=None, *, centre, scale, **config):
        self.config = self._check_config(**config)
        n = len(self.param_names)
        try:
            c = np.zeros(n) if coeffs is None else np.array(coeffs, dtype=float).ravel()
        except (TypeError, ValueError):
            raise InputError(f"{self.name} model coefficients must be numbers, got {coeffs!r}") from None
        if c.size != n:
            raise InputError(f"{self.name} model with {self.config} takes {n} coefficients "
                             f"({', '.join(self.param_names)}), got {c.size}")
        if not np.all(np.isfinite(c)):
            raise InputError(f"{self.name} model coefficients must be finite")
        self.coeffs = c
        self.centre = check_pair(centre, "centre")
        self.scale = check_pair(scale, "scale")
        if np.any(self.scale <= 0):
            raise InputError(f"`scale` must be positive, got {self.scale.tolist()}")
        self.coeffs.setflags(write=False)
        self.centre.setflags(write=False)
        self.scale.setflags(write=False)

    # -- configuration ---------------------------------------------------------------------
    @classmethod
    def _check_config(cls, **config) -> dict:
        raise NotImplementedError

    @property
    def param_names(self) -> tuple[str, ...]:
        raise NotImplementedError

    @property
    def theta_names(self) -> tuple[str, ...]:
        """Names of ``theta``: coefficients then the centre."""
        return self.param_names + ("u0", "v0")

    @property
    def theta(self) -> np.ndarray:
        return np.concatenate([self.coeffs, self.centre])

    def params(self) -> dict:
        """Coefficients by name (dimensionless)."""
        return dict(zip(self.param_names, map(float, self.coeffs)))

    def with_theta(self, theta) -> "DistortionModel":
        theta = np.asarray(theta, dtype=float)
        return type(self)(theta[:-2], centre=theta[-2:], scale=self.scale, **self.config)

    def with_coeffs(self, coeffs) -> "DistortionModel":
        return type(self)(coeffs, centre=self.centre, scale=self.scale, **self.config)

    def identity_like(self) -> "DistortionModel":
        return self.with_coeffs(np.zeros(len(self.param_names)))

    # -- the closed-form map -------------------------------------------------------------
    def _g(self, x, level=2):
        """Return ``g(x)`` (N,2), ``dg/dx`` (N,2,2), ``dg/dcoeffs`` (N,2,P) at normalised ``x``;
        ``level`` 0 = value only (the Jacobians are None), 1 = value and dg/dx, 2 = all."""
        raise NotImplementedError

    def forward(self, q, jacobians=False):
        """The closed-form direction at pixels ``q``; with ``jacobians`` also
        ``d_out/dq`` (N,2,2) and ``d_out/dtheta`` (N,2,P+2)."""
        q = check_points(q)
        S = self.scale
        x = (q - self.centre) / S
        g, dg_dx, dg_dc = self._g(x, 2 if jacobians else 0)
        out = self.centre + S * g
        if not jacobians:
            return out
        # d out_i / d q_j = S_i dg_i/dx_j / S_j ;  d out / d c = I - d out / d q
        d_dq = dg_dx * (S[None, :, None] / S[None, None, :])
        d_dtheta = np.empty((len(q), 2, dg_dc.shape[2] + 2))
        d_dtheta[:, :, :-2] = dg_dc * S[None, :, None]
        d_dtheta[:, :, -2:] = np.eye(2)[None] - d_dq
        return out, d_dq, d_dtheta

    def forward_dq(self, q):
        """The closed-form direction's value (N, 2) and d_out/dq (N, 2, 2) only, at pixels ``q``
        (N, 2) taken as given (no checks): what the Newton inverse and the pose solvers need."""
        S = self.scale
        g, dg_dx, _ = self._g((q - self.centre) / S, 1)
        return self.centre + S * g, dg_dx * (S[None, :, None] / S[None, None, :])

    def forward_xy(self, qx, qy, level, values=True):
        """The closed form at pixels given component-major, as two arrays ``qx``, ``qy`` of one
        shape ``s`` (what the vectorised refinement uses): ``(ux, uy)`` (None with
        ``values=False``), ``d out/dq`` as the four entries ``(a, b, c, d)`` of ``[[a, b], [c, d]]``
        (level >= 1, else None) and ``d out/dtheta`` (2, P + 2) + ``s`` (level 2, else None).
        This generic version goes through :meth:`forward`; families override it when a
        component-major evaluation pays."""
        shape = np.shape(qx)
        q = np.column_stack([np.ravel(qx), np.ravel(qy)])
        if level < 1:
            out = self.forward(q)
            return ((out[:, 0].reshape(shape), out[:, 1].reshape(shape)) if values else None), None, None
        if level == 1:
            out, dq = self.forward_dq(q)
            dt = None
        else:
            out, dq, dt = self.forward(q, jacobians=True)
            dt = dt.transpose(1, 2, 0).reshape((2, dt.shape[2]) + shape)
        u = (out[:, 0].reshape(shape), out[:, 1].reshape(shape)) if values else None
        return u, tuple(dq[:, i, j].reshape(shape) for i, j in ((0, 0), (0, 1), (1, 0), (1, 1))), dt

    def closed_form_coeffs(self, x_in, x_out):
        """Least-squares coefficients for normalised pairs ``x_in`` -> ``x_out`` (N, 2) of the
        closed-form direction (the model's centre and scale kept): the linear least-squares fit of
        the map's linearisation about zero coefficients, ``x_out = g0(x_in) + B(x_in) k``, exact
        for families linear in their coefficients (eq. 15 for the paper's). Families whose map is
        linear in another form override it."""
        g0, _, B = self.identity_like()._g(x_in)
        return least_squares([B[:, 0], B[:, 1]], [x_out[:, 0] - g0[:, 0], x_out[:, 1] - g0[:, 1]])

    def inverse_info(self, target, q0=None, **kw) -> InverseResult:
        """The iterative direction: solve ``forward(q) = target`` (see :func:`invert`)."""
        target, q0 = self._checked_start(target, q0)
        return invert(self.forward_dq, target, q0, **kw)

    @staticmethod
    def _checked_start(target, q0):
        """``(target, q0)`` checked as (N, 2) points of one shape (``q0`` may be None)."""
        target = check_points(target, "target")
        if q0 is not None:
            q0 = check_points(q0, "q0")
            if q0.shape != target.shape:
                raise InputError(f"`q0` has shape {q0.shape}, expected {target.shape} like the points")
        return target, q0

    def inverse(self, target, q0=None, jacobians=False):
        """Iterative direction with optional Jacobians by the implicit function theorem:
        ``dq/dtarget = (dF/dq)^-1`` and ``dq/dtheta = -(dF/dq)^-1 dF/dtheta``."""
        res = self.inverse_info(target, q0)
        if not jacobians:
            return res.q
        d_dt, d_dtheta = self.inverse_jacobians(res.q)
        return res.q, d_dt, d_dtheta

    def inverse_jacobians(self, q):
        """Jacobians of the iterative direction at its solution ``q`` (NaN rows stay NaN):
        ``(dq/dtarget (N,2,2), dq/dtheta (N,2,P+2))``."""
        n = len(q)
        inv = np.full((n, 2, 2), np.nan)
        d_dtheta = np.full((n, 2, len(self.theta)), np.nan)
        ok = np.all(np.isfinite(q), axis=1)
        if ok.any():
            _, Fq, Ft = self.forward(q[ok], jacobians=True)
            Finv = inv2x2(Fq)
            inv[ok] = Finv
            d_dtheta[ok] = -np.matmul(Finv, Ft)
        return inv, d_dtheta

    # -- directions by name ----------------------------------------------------------------
    def undistort(self, q_distorted, jacobians=False):
        """Distorted pixels -> ideal (pinhole) pixels. NaN where the iterative solve failed."""
        if self.closed_form == "undistort":
            return self.forward(q_distorted, jacobians)
        return self.inverse(q_distorted, jacobians=jacobians)

    def distort(self, q_ideal, jacobians=False, q0=None):
        """Ideal pixels -> distorted pixels. NaN where the iterative solve failed.
        ``q0`` is an optional starting guess for the iterative direction."""
        if self.closed_form == "distort":
            return self.forward(q_ideal, jacobians)
        return self.inverse(q_ideal, q0=q0, jacobians=jacobians)

    def undistort_info(self, q_distorted) -> InverseResult:
        if self.closed_form == "undistort":
            q = self.forward(q_distorted)
            return InverseResult(q, np.all(np.isfinite(q), axis=1), 0, 0.0)
        return self.inverse_info(q_distorted)

    def distort_info(self, q_ideal) -> InverseResult:
        if self.closed_form == "distort":
            q = self.forward(q_ideal)
            return InverseResult(q, np.all(np.isfinite(q), axis=1), 0, 0.0)
        return self.inverse_info(q_ideal)

    # -- serialisation -------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"name": self.name, "config": dict(self.config), "closed_form": self.closed_form,
                "params": self.params(), "centre": [float(v) for v in self.centre],
                "scale": [float(v) for v in self.scale]}

    def __repr__(self):
        p = ", ".join(f"{k}={v:.6g}" for k, v in self.params().items())
        return (f"{type(self).__name__}({p}; centre=({self.centre[0]:.3f}, {self.centre[1]:.3f}), "
                f"scale=({self.scale[0]:g}, {self.scale[1]:g}))")

    def __eq__(self, other):
        return (type(self) is type(other) and self.config == other.config
                and np.array_equal(self.coeffs, other.coeffs) and np.array_equal(self.centre, other.centre)
                and np.array_equal(self.scale, other.scale))

    __hash__ = None
