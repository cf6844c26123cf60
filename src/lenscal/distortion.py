"""Lens-distortion models, side by side, in one registry.

Every model maps pixels to pixels and has the form ``q_out = c + S * g((q_in - c) / S)`` where
``c = (u0, v0)`` is the model's centre and ``S = (sx, sy)`` its normalisation scale in pixels, so
that the coefficients are dimensionless. Each model is closed form in one direction
(``closed_form``); the other direction is the shared damped Newton solver :func:`invert`, which
reports points that did not converge (they come back NaN from :meth:`DistortionModel.distort` /
:meth:`DistortionModel.undistort`; use the ``*_info`` methods to see why).

Parameter vector ``theta`` = the model's coefficients followed by the centre ``(u0, v0)``.
Jacobians are shaped ``(N, 2, k)``: dependent axes first.

Models:
- ``polynomial`` — the paper's NLPD model (eqs. 2, 13), closed form distorted -> undistorted:
  ``q_p = q_d - S * delta(x)``, ``x = (q_d - c)/S``, with radial ``k1..k4`` (``x * sum k_i r^2i``),
  tangential ``p1 (3x^2+y^2, 2xy) + p2 (2xy, x^2+3y^2)`` and thin prism ``s1 (r^2, 0) + s2 (0, r^2)``.
- ``opencv`` — OpenCV's Brown-Conrady model, closed form undistorted -> distorted, coefficients
  ``k1 k2 p1 p2 [k3] [k4 k5 k6] [s1 s2 s3 s4]`` (4, 5, 8 or 12 of them); its centre is the
  principal point ``(cx, cy)`` and its scale the focal lengths ``(fx, fy)``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .errors import InputError

__all__ = ["DistortionModel", "PolynomialModel", "OpenCVModel", "MODELS", "make_model",
           "model_from_dict", "invert", "InverseResult", "check_points", "inv2x2", "matmul2"]


def inv2x2(A):
    """Inverses of a stack of 2x2 matrices (N, 2, 2), in closed form."""
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    out = np.empty_like(A)
    out[:, 0, 0] = A[:, 1, 1] / det
    out[:, 0, 1] = -A[:, 0, 1] / det
    out[:, 1, 0] = -A[:, 1, 0] / det
    out[:, 1, 1] = A[:, 0, 0] / det
    return out


def matmul2(A, B):
    """Stacked products A (N, 2, 2) @ B (N, 2, k)."""
    return np.matmul(A, B)


def _stack2x2(entries):
    """(N, 2, 2) matrices from their four entries ``(a, b, c, d)`` of ``[[a, b], [c, d]]``, each (N,)."""
    a, b, c, d = entries
    M = np.empty((len(a), 2, 2))
    M[:, 0, 0], M[:, 0, 1], M[:, 1, 0], M[:, 1, 1] = a, b, c, d
    return M


def check_points(q, name="q") -> np.ndarray:
    """``q`` as a float64 (N, 2) array; InputError naming ``name`` otherwise. NaN rows are allowed."""
    try:
        a = np.asarray(q, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"`{name}` must be an (N, 2) array of pixel coordinates") from None
    if a.ndim != 2 or a.shape[1] != 2:
        raise InputError(f"`{name}` must have shape (N, 2), got {a.shape}")
    if np.isinf(a).any():
        raise InputError(f"`{name}` has infinite coordinates")
    return a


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


def invert(forward, target, q0=None, *, tol=1e-10, max_iter=60) -> InverseResult:
    """Solve ``forward(q) = target`` per point by damped Newton.

    ``forward(q)`` returns ``(value (N,2), d_value_dq (N,2,2))``. Each point takes the full Newton
    step when it lowers its residual, else the step is quartered (up to 15 times, down to 2^-30 of
    the Newton step; each try is one evaluation on the points that need it); a point whose
    residual cannot be lowered is given up. A point converges when its residual is below ``tol``
    pixels at a root where ``forward`` preserves orientation (det and trace of its Jacobian > 0; a
    root beyond a fold of a distortion model is spurious); the others are reported (``converged``
    False, NaN), never silently returned.
    """
    t = np.asarray(target, dtype=float)
    q = t.copy() if q0 is None else np.array(q0, dtype=float)
    start_ok = np.all(np.isfinite(q), axis=1)
    q[~start_ok] = t[~start_ok]
    conv = np.zeros(len(t), bool)
    idx = np.flatnonzero(np.all(np.isfinite(t), axis=1) & np.all(np.isfinite(q), axis=1))
    it = 0
    if idx.size:
        f, J = forward(q[idx])
        r = f - t[idx]
        err = np.hypot(r[:, 0], r[:, 1])
        while idx.size:
            done = err < tol
            if done.any():
                # a root where forward is not orientation-preserving lies beyond a fold: not a solution
                conv[idx[done & _orientation_preserving(J)]] = True
                keep = ~done
                idx, r, err, J = idx[keep], r[keep], err[keep], J[keep]
                if not idx.size:
                    break
            if it == max_iter:
                break
            it += 1
            step = matmul2(inv2x2(J), r[:, :, None])[:, :, 0]
            step[~np.all(np.isfinite(step), axis=1)] = 0.0
            base = q[idx]
            cand = base - step
            fc, Jc = forward(cand)
            rc = fc - t[idx]
            ec = np.hypot(rc[:, 0], rc[:, 1])
            worse = ~(ec < err)
            for h in range(1, 16):
                if not worse.any():
                    break
                w = np.flatnonzero(worse)
                cand[w] = base[w] - 0.25 ** h * step[w]
                fw, Jw = forward(cand[w])
                rc[w] = fw - t[idx[w]]
                Jc[w] = Jw
                ec[w] = np.hypot(rc[w, 0], rc[w, 1])
                worse[w] = ~(ec[w] < err[w])
            ok = ~worse  # points that could not decrease are given up (not converged)
            q[idx[ok]] = cand[ok]
            idx, r, err, J = idx[ok], rc[ok], ec[ok], Jc[ok]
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
        self.centre = _pair(centre, "centre")
        self.scale = _pair(scale, "scale")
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

    def _forward_dq(self, q):
        """Forward value and d_out/dq only (what the Newton inverse needs)."""
        S = self.scale
        g, dg_dx, _ = self._g((q - self.centre) / S, 1)
        return self.centre + S * g, dg_dx * (S[None, :, None] / S[None, None, :])

    def inverse_info(self, target, q0=None, **kw) -> InverseResult:
        """The iterative direction: solve ``forward(q) = target`` (see :func:`invert`)."""
        target = check_points(target, "target")
        if q0 is not None:
            q0 = check_points(q0, "q0")
            if q0.shape != target.shape:
                raise InputError(f"`q0` has shape {q0.shape}, expected {target.shape} like the points")
        return invert(self._forward_dq, target, q0, **kw)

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
            d_dtheta[ok] = -matmul2(Finv, Ft)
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


def _pair(v, name):
    try:
        a = np.array(v, dtype=float).ravel()
    except (TypeError, ValueError):
        raise InputError(f"`{name}` must be two numbers") from None
    if a.size == 1:
        a = np.repeat(a, 2)
    if a.size != 2 or not np.all(np.isfinite(a)):
        raise InputError(f"`{name}` must be two finite numbers, got {v!r}")
    return a


def _flag(v, name):
    if not isinstance(v, (bool, np.bool_)):
        raise InputError(f"model option `{name}` must be true or false, got {v!r}")
    return bool(v)


class PolynomialModel(DistortionModel):
    """The paper's polynomial model (eq. 2/13), closed form distorted -> undistorted.

    Options: ``radial`` 0-4 (k1..k4), ``tangential`` (p1, p2), ``prism`` (s1, s2).
    """

    name = "polynomial"
    closed_form = "undistort"

    @classmethod
    def _check_config(cls, radial=2, tangential=True, prism=False):
        if isinstance(radial, bool) or not isinstance(radial, (int, np.integer)) or not 0 <= radial <= 4:
            raise InputError(f"model option `radial` must be an integer 0..4, got {radial!r}")
        return {"radial": int(radial), "tangential": _flag(tangential, "tangential"),
                "prism": _flag(prism, "prism")}

    @property
    def param_names(self):
        c = self.config
        return (tuple(f"k{i + 1}" for i in range(c["radial"]))
                + (("p1", "p2") if c["tangential"] else ()) + (("s1", "s2") if c["prism"] else ()))

    def _delta_parts(self, x, level):
        """Component-major pieces of :meth:`delta`: ``(Du, Dv)``, ``(J00, J01, J10, J11)`` (or None,
        level 0) and the basis ``B`` (2, P, N) (or None below level 2), every array contiguous."""
        return self._delta_xy(x[:, 0], x[:, 1], level)

    def _delta_xy(self, X, Y, level, values=True):
        """:meth:`_delta_parts` of normalised coordinates given as two arrays ``X``, ``Y`` of any
        (equal) shape ``s``: the pieces have shape ``s``, the basis (2, P) + ``s``.
        ``values=False`` skips ``(Du, Dv)`` (returned as None; for Jacobian-only calls).
        Radial sums by Horner's rule: ``R = sum k_i r^2i``, ``dR = dR/d(r^2)``."""
        c = self.config
        k = self.coeffs
        nr, tang, prism = c["radial"], c["tangential"], c["prism"]
        XX, YY = X * X, Y * Y
        r2 = XX + YY
        zero = np.zeros(X.shape)
        R = dR = zero
        if nr:
            R = np.full(X.shape, k[nr - 1])
            dR = np.full(X.shape, nr * k[nr - 1]) if nr > 1 else R
            for i in range(nr - 2, -1, -1):
                R = R * r2 + k[i]
                dR = dR * r2 + (i + 1) * k[i]
            R = R * r2
        if tang:
            p1, p2 = k[nr], k[nr + 1]
            XY2 = 2 * (X * Y)
        B = None
        if level >= 2:
            B = np.empty((2, len(k)) + X.shape)
            rp = r2
            for i in range(nr):
                if i:
                    rp = rp * r2
                np.multiply(X, rp, out=B[0, i])
                np.multiply(Y, rp, out=B[1, i])
            if tang:
                B[0, nr] = 3 * XX + YY
                B[1, nr] = B[0, nr + 1] = XY2
                B[1, nr + 1] = XX + 3 * YY
            if prism:
                B[0, -2] = B[1, -1] = r2
                B[1, -2] = B[0, -1] = 0.0
        D = None
        if values:
            Du, Dv = X * R, Y * R
            if tang:
                Du += p1 * (3 * XX + YY) + p2 * XY2
                Dv += p1 * XY2 + p2 * (XX + 3 * YY)
            if prism:
                Du += k[-2] * r2
                Dv += k[-1] * r2
            D = (Du, Dv)
        if level < 1:
            return D, None, None
        dR2 = 2 * dR
        J00 = R + XX * dR2
        J11 = R + YY * dR2
        J01 = X * Y * dR2 if nr else zero
        if tang:
            off = 2 * (p1 * Y + p2 * X)
            J00 = J00 + (6 * p1) * X + (2 * p2) * Y
            J11 = J11 + (2 * p1) * X + (6 * p2) * Y
            J01 = J01 + off
        J10 = J01
        if prism:
            s1, s2 = k[-2], k[-1]
            J00 = J00 + (2 * s1) * X
            J10 = J01 + (2 * s2) * X
            J01 = J01 + (2 * s1) * Y
            J11 = J11 + (2 * s2) * Y
        return D, (J00, J01, J10, J11), B

    def delta(self, x, level=2):
        """``delta(x)`` (N,2), ``d delta/dx`` (N,2,2), basis ``d delta/dcoeffs`` (N,2,P).
        ``level`` as in :meth:`DistortionModel._g` (Jacobians not asked for are None)."""
        (Du, Dv), Jc, B = self._delta_parts(x, level)
        D = np.column_stack([Du, Dv])
        if Jc is None:
            return D, None, None
        J = np.empty((len(x), 2, 2))
        J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1] = Jc
        return D, J, (np.ascontiguousarray(B.transpose(2, 0, 1)) if level >= 2 else None)

    def _forward_xy(self, qx, qy, level, values=True):
        """The closed form at pixels given as two arrays ``qx``, ``qy`` of one shape ``s``,
        component-major: ``(ux, uy)`` (None with ``values=False``), ``d out/dq`` as the four
        entries ``(a, b, c, d)`` of ``[[a, b], [c, d]]`` (level >= 1, else None) and ``d out/dtheta``
        (2, P + 2) + ``s`` (level 2, else None). ``out = q - S delta``, ``d out/dq = I - S
        (d delta/dx) / S``, ``d out/dcoeffs = -S B``, ``d out/dc = S (d delta/dx) / S``."""
        S, c = self.scale, self.centre
        D, Jc, B = self._delta_xy((qx - c[0]) / S[0], (qy - c[1]) / S[1], level, values)
        out = None if D is None else (qx - S[0] * D[0], qy - S[1] * D[1])
        if level < 1:
            return out, None, None
        J00, J01, J10, J11 = Jc
        rho = S[0] / S[1]
        dq = (1 - J00, -J01 * rho, -J10 / rho, 1 - J11)
        if level < 2:
            return out, dq, None
        P = B.shape[1]
        dt = np.empty((2, P + 2) + np.shape(qx))
        np.multiply(B[0], -S[0], out=dt[0, :P])
        np.multiply(B[1], -S[1], out=dt[1, :P])
        dt[0, P], dt[0, P + 1], dt[1, P], dt[1, P + 1] = J00, J01 * rho, J10 / rho, J11
        return out, dq, dt

    def forward(self, q, jacobians=False):
        """As :meth:`DistortionModel.forward`, assembled from :meth:`_forward_xy`."""
        q = check_points(q)
        (ux, uy), dq, dt = self._forward_xy(q[:, 0], q[:, 1], 2 if jacobians else 0)
        out = np.column_stack([ux, uy])
        if not jacobians:
            return out
        return out, _stack2x2(dq), dt.transpose(2, 0, 1).copy()

    def _forward_dq(self, q):
        (ux, uy), dq, _ = self._forward_xy(q[:, 0], q[:, 1], 1)
        return np.column_stack([ux, uy]), _stack2x2(dq)

    def rescaled(self, new_scale: float) -> "PolynomialModel":
        """The same pixel map with coefficients expressed on another (isotropic) normalisation scale.

        Exact: a radial coefficient of degree 2i scales by (S'/S)^(2i), tangential and prism ones by S'/S.
        """
        if self.scale[0] != self.scale[1]:
            raise InputError("only an isotropic scale can be changed exactly")
        f = float(new_scale) / self.scale[0]
        c = np.array(self.coeffs)
        j = 0
        for i in range(1, self.config["radial"] + 1):
            c[j] *= f ** (2 * i)
            j += 1
        c[j:] *= f
        return PolynomialModel(c, centre=self.centre, scale=float(new_scale), **self.config)

    def _g(self, x, level=2):
        D, J, B = self.delta(x, level)
        return x - D, (np.eye(2)[None] - J) if level >= 1 else None, -B if level >= 2 else None


class OpenCVModel(DistortionModel):
    """OpenCV's model (calib3d docs), closed form undistorted -> distorted, normalised by
    the focal lengths ``scale = (fx, fy)`` about the principal point ``centre = (cx, cy)``.

    Option ``n`` = number of coefficients, 4 (k1 k2 p1 p2), 5 (+k3), 8 (+k4 k5 k6, rational) or
    12 (+s1 s2 s3 s4, thin prism), in OpenCV's order.
    """

    name = "opencv"
    closed_form = "distort"
    _NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4")

    @classmethod
    def _check_config(cls, n=5):
        if isinstance(n, bool) or n not in (4, 5, 8, 12):
            raise InputError(f"model option `n` of the opencv model must be 4, 5, 8 or 12, got {n!r}")
        return {"n": int(n)}

    @property
    def param_names(self):
        return self._NAMES[: self.config["n"]]

    def opencv_vector(self) -> np.ndarray:
        """The coefficients in the order cv2 functions take them."""
        return np.array(self.coeffs)

    def _g(self, x, level=2):
        n = self.config["n"]
        k = np.zeros(12)
        k[:n] = self.coeffs
        k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = k
        X, Y = x[:, 0], x[:, 1]
        r2 = X * X + Y * Y
        r4 = r2 * r2
        r6 = r4 * r2
        num = 1 + k1 * r2 + k2 * r4 + k3 * r6
        den = 1 + k4 * r2 + k5 * r4 + k6 * r6
        rad = num / den
        drad = ((k1 + 2 * k2 * r2 + 3 * k3 * r4) * den - num * (k4 + 2 * k5 * r2 + 3 * k6 * r4)) / den ** 2
        g = np.empty_like(x)
        g[:, 0] = X * rad + 2 * p1 * X * Y + p2 * (r2 + 2 * X * X) + s1 * r2 + s2 * r4
        g[:, 1] = Y * rad + p1 * (r2 + 2 * Y * Y) + 2 * p2 * X * Y + s3 * r2 + s4 * r4
        if level == 0:
            return g, None, None
        J = np.empty((len(x), 2, 2))
        J[:, 0, 0] = rad + 2 * X * X * drad + 2 * p1 * Y + 6 * p2 * X + (2 * s1 + 4 * s2 * r2) * X
        J[:, 0, 1] = 2 * X * Y * drad + 2 * p1 * X + 2 * p2 * Y + (2 * s1 + 4 * s2 * r2) * Y
        J[:, 1, 0] = 2 * X * Y * drad + 2 * p1 * X + 2 * p2 * Y + (2 * s3 + 4 * s4 * r2) * X
        J[:, 1, 1] = rad + 2 * Y * Y * drad + 6 * p1 * Y + 2 * p2 * X + (2 * s3 + 4 * s4 * r2) * Y
        if level == 1:
            return g, J, None
        B = np.zeros((len(x), 2, 12))
        for col, rp in ((0, r2), (1, r4), (4, r6)):
            B[:, 0, col] = X * rp / den
            B[:, 1, col] = Y * rp / den
        for col, rp in ((5, r2), (6, r4), (7, r6)):
            B[:, 0, col] = -X * rad * rp / den
            B[:, 1, col] = -Y * rad * rp / den
        B[:, 0, 2], B[:, 1, 2] = 2 * X * Y, r2 + 2 * Y * Y
        B[:, 0, 3], B[:, 1, 3] = r2 + 2 * X * X, 2 * X * Y
        B[:, 0, 8], B[:, 0, 9] = r2, r4
        B[:, 1, 10], B[:, 1, 11] = r2, r4
        return g, J, B[:, :, :n]


MODELS: dict[str, type[DistortionModel]] = {m.name: m for m in (PolynomialModel, OpenCVModel)}


def make_model(name: str, *, centre, scale, coeffs=None, **config) -> DistortionModel:
    """A model from the registry by ``name`` with its options (unknown name/option -> InputError)."""
    if not isinstance(name, str) or name not in MODELS:
        raise InputError(f"unknown distortion model {name!r}; known: {', '.join(MODELS)}")
    cls = MODELS[name]
    try:
        return cls(coeffs, centre=centre, scale=scale, **config)
    except TypeError as e:
        raise InputError(f"bad option for the {name} model: {e}") from None


def model_from_dict(d) -> DistortionModel:
    """Inverse of :meth:`DistortionModel.to_dict`."""
    if not isinstance(d, dict) or "name" not in d:
        raise InputError("distortion model must be an object with `name`, `config`, `params`, `centre`, `scale`")
    for key in ("params", "centre", "scale"):
        if key not in d:
            raise InputError(f"distortion model is missing `{key}`")
    name = d["name"]
    config = d.get("config", {})
    if not isinstance(config, dict):
        raise InputError("distortion model `config` must be an object")
    probe = make_model(name, centre=d["centre"], scale=d["scale"], **config)
    params = d["params"]
    if not isinstance(params, dict) or set(params) != set(probe.param_names):
        raise InputError(f"distortion model `params` must have exactly {', '.join(probe.param_names)}")
    coeffs = [params[k] for k in probe.param_names]
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in coeffs):
        raise InputError("distortion model `params` must be numbers")
    return probe.with_coeffs(coeffs)

