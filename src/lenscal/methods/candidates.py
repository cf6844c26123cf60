"""The selection's candidates (:mod:`lenscal.methods.select`): the families' ladders, a candidate's
record, and every member's second-order scores about a fitted member.

At a fitted member of a family, the normal equations of the family's richest model, every view's
pose eliminated (:func:`lenscal.methods.refine.view_blocks`), give each member's fit on all views
(its training energy) and, with leave-one-view-out folds, its fit without each view and the
held-out view's residual after its own pose step, to second order in the change of the global
parameters (K, coefficients, centre; one Gauss-Newton step, exact for a problem linear in them),
in the refinement's internal coordinates, where the flat centre/tangential valley is straight.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from ..models import make_model
from .fit import _valley_parameterisation
from .refine import ViewBlocks, view_blocks

__all__ = ["RICHEST", "BASE_MEMBER", "BLOCK_ENTRIES", "ladder", "neighbours", "describe", "Candidate", "view_folds",
           "embed", "prior_terms", "chunked_view_blocks", "score_family", "sum_se"]

# the richest member of each family: every member is nested in it, and the scores are taken from its
# normal equations (:func:`score_family`)
RICHEST = {"polynomial": {"radial": 6, "tangential": True, "prism": True},
           "rational": {"num": 3, "den": 3, "tangential": True, "prism": True},
           "fisheye": {"radial": 4, "tangential": True}}
# the member of each family fitted from scratch (its closed form is well conditioned)
BASE_MEMBER = {"polynomial": {"radial": 2, "tangential": True, "prism": False},
               "rational": {"num": 0, "den": 1, "tangential": True, "prism": False},
               "fisheye": {"radial": 3, "tangential": True}}


def ladder(family) -> list[dict]:
    """Every configuration of ``family`` scored, simplest first: the radial (numerator,
    denominator) orders, the thin prism or not, and the polynomial's identity. The polynomial
    always with the tangential terms (with the centre free they cost nothing measurable on the
    paper's lenses where the lens has none, and a lens with some needs them: the flat
    centre/tangential valley makes their need invisible to held-out errors); the wide families
    with and without them: on a wide lens without decentring they cost 20-40 % of the
    whole-image field error (simulated division lens, 12 views: rational 0/1 0.016 vs 0.023 px)."""
    if family == "polynomial":
        return [{"radial": 0, "tangential": False, "prism": False}] + [
            {"radial": r, "tangential": True, "prism": q} for r, q in itertools.product(range(1, 7), (False, True))]
    if family == "rational":
        return [{"num": a, "den": b, "tangential": t, "prism": q}
                for a, b, t, q in itertools.product(range(4), range(1, 4), (True, False), (False, True))]
    if family == "fisheye":
        return [{"radial": r, "tangential": t} for r, t in itertools.product(range(5), (True, False))]
    raise ValueError(f"no ladder for family {family!r}")


def neighbours(family, config) -> list[dict]:
    """The configurations one step from ``config`` in the family's ladder: one radial (numerator,
    denominator) coefficient more or less, the thin prism added or removed."""
    c = dict(config)
    if family == "polynomial" and c["radial"] == 0:
        return [{"radial": 1, "tangential": True, "prism": False}]
    orders = {"polynomial": (("radial", 1, 6),), "rational": (("num", 0, 3), ("den", 1, 3)),
              "fisheye": (("radial", 0, 4),)}[family]
    out = []
    for name, lo, hi in orders:
        if c[name] < hi:
            out.append(dict(c, **{name: c[name] + 1}))
        if c[name] > lo:
            out.append(dict(c, **{name: c[name] - 1}))
    if family == "rational":  # both orders at once: the division model 0/1 is two steps from 1/2
        for d in (1, -1):
            if 0 <= c["num"] + d <= 3 and 1 <= c["den"] + d <= 3:
                out.append(dict(c, num=c["num"] + d, den=c["den"] + d))
    if "prism" in c:
        out.append(dict(c, prism=not c["prism"]))
    if family != "polynomial":  # the wide families with or without the tangential terms
        out.append(dict(c, tangential=not c["tangential"]))
    if family == "polynomial" and c["radial"] == 1 and not c["prism"]:
        out.append({"radial": 0, "tangential": False, "prism": False})
    return out


def describe(family, config) -> str:
    """A short name: "polynomial radial=3 tangential", "rational 1/2 tangential prism", "fisheye radial=3"."""
    if family == "rational":
        head = f"rational {config['num']}/{config['den']}"
    else:
        head = f"{family} radial={config['radial']}"
    flags = [k for k in ("tangential", "prism") if config.get(k)]
    return " ".join([head] + flags)


@dataclass
class Candidate:
    family: str
    config: dict
    n_coeffs: int
    heldout_sse: np.ndarray | None = None   # (V,) px^2, each view's held-out residual energy
    train_sse: float | None = None          # px^2, on all views
    model: object = None                     # its (linearised or fitted) model
    fitted: object = None                    # FullRefinement when fitted in full
    one_to_one: object = None                # OneToOne of the checked model
    checked_dense: bool = False              # one_to_one is the dense check of the fitted model
    start_K: np.ndarray | None = None        # its K, linearised (the start of its full fit)
    outer_sse: np.ndarray | None = None      # (V',) px^2: the extrapolation test's outer-corner energies
    note: str = ""

    @property
    def name(self):
        return describe(self.family, self.config)

    @property
    def key(self):
        return (self.family, tuple(sorted(self.config.items())))


def view_folds(V):
    """Leave-one-view-out: the smallest change to the training set, so the second-order refits
    are the most accurate (K-fold with K = V)."""
    return np.arange(V), V


def embed(model, family):
    """The richest model of ``family`` with ``model``'s coefficients (zeros elsewhere) and centre."""
    rich = make_model(family, centre=model.centre, scale=model.scale, **RICHEST[family])
    values = model.params()
    return rich.with_coeffs([values.get(n, 0.0) for n in rich.param_names])


def prior_terms(names, x, weight):
    """Normal matrix and gradient of the centre prior ``w (centre - principal point)``."""
    ng = len(names)
    A, b = np.zeros((ng, ng)), np.zeros(ng)
    if not weight:
        return A, b
    for c, u in (("cx", "u0"), ("cy", "v0")):
        row = np.zeros(ng)
        row[names.index(u)], row[names.index(c)] = weight, -weight
        r = weight * (x[names.index(u)] - x[names.index(c)])
        A += np.outer(row, row)
        b += row * r
    return A, b


# view_blocks over chunks of views of at most this many (corner x parameter) entries: 100k
# corners of the paper's model (~20 parameters), 10k of a residual field (~210): its memory is
# that of a chunk (~0.3 GB), not of every view
BLOCK_ENTRIES = 2_000_000


def chunked_view_blocks(obs, rich, rf):
    """:func:`view_blocks` of ``rich`` at ``rf``, computed over chunks of views (exact: each view's
    block is its own), so that its Jacobians take the memory of a chunk, not of every view."""
    qs = [v.corners for v in obs.views]
    step = max(1, BLOCK_ENTRIES // (obs.board.size * (10 + len(rich.theta))))
    rv, tv = np.asarray(rf.rvecs, float), np.asarray(rf.tvecs, float)
    out = None
    for i in range(0, len(qs), step):
        part = view_blocks(qs[i:i + step], obs.board.object_points(), rich, rf.K, rv[i:i + step], tv[i:i + step])
        if i == 0 and len(qs) <= step:
            return part
        if out is None:  # filled chunk by chunk: no second copy of the (V, ng, ng) blocks
            out = ViewBlocks(part.names, *(np.empty((len(qs),) + getattr(part, f).shape[1:], getattr(part, f).dtype)
                                           for f in ("e", "b", "S", "n")))
        for f in ("e", "b", "S", "n"):
            getattr(out, f)[i:i + step] = getattr(part, f)
    return out


def score_family(obs, rf, family, fold_of, n_folds, with_cv):
    """Every member of ``family``'s ladder scored at the refinement ``rf`` (a fitted member):
    returns {key: Candidate}."""
    rich = embed(rf.model, family)
    vb = chunked_view_blocks(obs, rich, rf)
    names = vb.names
    K = rf.K
    x = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rich.theta])
    weight = (rf.diagnostics.get("centre_prior") or {}).get("weight") or 0.0
    Ap, bp = prior_terms(names, x, weight)
    # the linear steps in the refinement's internal coordinates, where the flat centre/tangential
    # valley is straight (removing views moves the centre far along it: in theta a curve)
    P = len(rich.theta)
    to_theta, theta_jac, from_theta = _valley_parameterisation(rich, np.arange(P))
    x[4:] = from_theta(rich.theta)
    T = np.eye(4 + P)
    T[4:, 4:] = theta_jac(x[4:])
    S_v = T.T @ vb.S @ T
    b_v = vb.b @ T
    Ap, bp = T.T @ Ap @ T, bp @ T
    S_all, b_all = S_v.sum(0) + Ap, b_v.sum(0) + bp
    if with_cv:
        S_f = np.stack([S_all - S_v[fold_of == k].sum(0) for k in range(n_folds)])
        b_f = np.stack([b_all - b_v[fold_of == k].sum(0) for k in range(n_folds)])
    coeff_names = list(rich.param_names)
    out = {}
    for config in ladder(family):
        probe = make_model(family, centre=rich.centre, scale=rich.scale, **config)
        keep = set(probe.param_names)
        free = np.array([i < 4 or n in ("u0", "v0") or n in keep for i, n in enumerate(names)])
        fix = ~free
        dx = np.zeros(len(x))
        dx[fix] = -x[fix]
        F = np.flatnonzero(free)

        def solve(S, b):
            d = np.sqrt(np.maximum(np.diagonal(S, axis1=-2, axis2=-1)[..., F], 1e-300))
            A = S[..., F[:, None], F] / (d[..., :, None] * d[..., None, :])
            rhs = -(b[..., F] + (S[..., F, :] @ dx if S.ndim == 2 else np.einsum("kij,j->ki", S[..., F, :], dx))) / d
            try:
                sol = np.linalg.solve(A, rhs[..., None])[..., 0] / d
            except np.linalg.LinAlgError:
                sol = np.linalg.lstsq(A, rhs, rcond=None)[0] / d if A.ndim == 2 else \
                    np.stack([np.linalg.lstsq(a, r, rcond=None)[0] for a, r in zip(A, rhs)]) / d
            D = np.broadcast_to(dx, sol.shape[:-1] + (len(x),)).copy()
            D[..., F] = sol
            return D

        D_all = solve(S_all, b_all)
        energy = vb.e + 2 * b_v @ D_all + np.einsum("i,vij,j->v", D_all, S_v, D_all)
        prior_e = float(D_all @ Ap @ D_all + 2 * bp @ D_all)
        cand = Candidate(family, config, len(probe.param_names), train_sse=max(float(energy.sum() + prior_e), 0.0))
        if with_cv:
            D_k = solve(S_f, b_f)[fold_of]  # (V, ng): each view's fold solution
            cand.heldout_sse = np.maximum(vb.e + 2 * np.einsum("vi,vi->v", b_v, D_k)
                                          + np.einsum("vi,vij,vj->v", D_k, S_v, D_k), 0.0)
        theta = to_theta(x[4:] + D_all[4:])
        values = dict(zip(coeff_names, theta[:-2]))
        cand.model = probe.with_theta(np.concatenate([[values[n] for n in probe.param_names], theta[-2:]]))
        cand.start_K = np.array([[x[0] + D_all[0], 0, x[2] + D_all[2]], [0, x[1] + D_all[1], x[3] + D_all[3]],
                                 [0, 0, 1.0]])
        out[cand.key] = cand
    return out


def sum_se(d) -> float:
    """The standard error of ``d.sum()`` for per-view differences ``d`` (V,) taken as independent
    draws: ``sqrt(V) * std(d)`` (0 for a single view)."""
    return float(np.sqrt(len(d)) * np.std(d, ddof=1)) if len(d) > 1 else 0.0
