"""Choosing the distortion model from the data (hmldc's default, ``model="auto"``).

Candidates are the members of three families, each nested in its richest configuration:
polynomial (radial 0-6, tangential, prism), rational (num 0-3 over den 1-3, with or without the
tangential terms, prism) and fisheye (radial 0-4, with or without the tangential terms). Each candidate is scored by its **held-out reprojection
error** in leave-one-view-out cross-validation: for every view, the candidate's parameters
fitted without it, the view re-posed with them, its residuals in the distorted image pooled over
all views (per-view sums of squares kept for the standard errors).

The folds are not refitted one by one. At a fitted member of a family, the normal equations of
the family's richest model, every view's pose eliminated (:func:`lenscal.methods.refine.view_blocks`),
give each candidate's fit without a view and the held-out view's residual after its own pose
step, to second order in the change of the parameters (one Gauss-Newton step on the global
parameters: K, coefficients, centre; exact for a problem linear in them;
:mod:`lenscal.methods.candidates`). ``benchmarks`` and the tests compare it with exact refits.

Parsimony: a local search along each family's ladder from its base member (polynomial: the
paper's radial 2 with tangential terms; rational 0/1 with tangential terms, the division model;
fisheye radial 3). At every fitted member all
members are scored about its fit; the search fits the unvisited neighbour of a fitted member (one
coefficient more or less, the thin prism; in the wide families also the tangential terms, and
for the rational both orders at once) that looks better than the current choice (a richer
polynomial member: better by ``LOOK_SE``), simpler
ones first (the rule below can only choose a member that was fitted), and scores it at its own
fit; in the wide families, whose base members are richer than many lenses need, it also fits
simpler neighbours the margin does not reject, and a neighbour whose estimate is not one-to-one
(its own fit may be: started from the closed form on its neighbour's fit when the estimate is
beyond the corners' reach). When no polynomial neighbour looks better, a richer member beyond
them whose estimate beats the choice by ``JUMP_SE`` is fitted (the ladder is not convex); a fit
that ends far above its estimate is refitted from the closed form. While searching, the current
choice among the members fitted so far (:func:`_choose`) is the simplest unless a richer one is
better by more than ``K_SE`` standard errors of the per-view differences; the family's choice at
the end is the simplest fitted member the best one does not beat by that margin
(:func:`_within_margin_of_best`, the one-standard-error rule); among members with as many
coefficients, the fisheye family's first on a wide lens (held-out views cannot see the image
corners, where the families part; a fisheye lens's projection is that family's), the polynomial's
otherwise. The families' choices then compete the same way, except that on a wide lens the
wide families' choice (fisheye or rational, by the same rule between them) stands unless the
polynomial's is better by the margin; and among the wide families' members the cross-validation
does not rank below that choice by the margin, the one that extrapolates best from the inner
corners to the outer ones is taken (:mod:`lenscal.methods.extrapolation`): held-out views cannot
see the image corners, where wide models part. Only candidates whose undistortion is
one-to-one over the whole image (:func:`lenscal.models.one_to_one.check_one_to_one`; coarse while
searching, dense for the pick) may be chosen. Fewer views than ``MIN_CV_VIEWS`` (6; leave-one-out
on 3-4 training views is too noisy to rank models): the Bayesian information criterion on the
training residuals instead, said so in the result.

The rational and fisheye families are tried, started from the polynomial choice's ideal image,
when the polynomial family needs radial order ``WIDE_RADIAL`` (4) or more, when the corners seen
reach ``WIDE_HALF_ANGLE`` (45 deg) from the optical axis (:func:`data_half_angle`), or when none of
the polynomial members is one-to-one (a wide lens); the paper's lenses stay polynomial.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .._runtime import staged, step
from ..errors import EstimationError
from ..models import make_model
from ..models.one_to_one import OneToOne, check_one_to_one
from .candidates import (BASE_MEMBER, RICHEST, Candidate, describe, ladder, neighbours, score_family, sum_se,
                         view_folds)
from .common import fit_full, model_template, refine
from .extrapolation import INNER_QUANTILE, outer_energies
from .fit import fit_closed_form

__all__ = ["select_model", "fit_from_anchor", "Selection", "sum_se", "ladder", "neighbours", "describe", "check_support",
           "RICHEST", "BASE_MEMBER", "MIN_CV_VIEWS", "data_half_angle", "choose_among", "is_one_to_one", "tied_with",
           "prefer_extrapolating"]

MIN_CV_VIEWS = 6   # each training split keeps at least 5 views
MIN_SUPPORT_VIEWS = 4  # a forced model is questioned by leave-one-view-out from 4 views (a warning only)
MAX_STEPS = 8     # refits along a family's ladder
WIDE_RADIAL = 4    # a polynomial choice of this radial order or more tries the wide families
K_SE = 1.0         # a richer model must lower the held-out error by this many standard errors
# a richer polynomial member is fitted only when its second-order estimate is better than the
# choice by this many standard errors: it is chosen only when its own fit is better by K_SE, and
# the estimates of the neighbours are within ~0.3 SE of their fits (the paper's soft lens, sigma
# 0.5, seed 2); an estimate only decides what to fit, never the choice
LOOK_SE = 0.5
WIDE_HALF_ANGLE = 45.0  # deg: corners seen this far from the optical axis try the wide families
# the fisheye family fits a simpler neighbour unless its second-order score is worse by this many
# standard errors (others: K_SE): about a richer fit that estimate is biased in this nonlinear
# family (simulated 136-degree fisheye, sigma 0.1, seed 2: radial 2 scored 1e-4 px worse about
# radial 3's fit, beyond K_SE, and its whole-image field error is 50x lower)
STEP_DOWN_SE = {"fisheye": 5.0}


def data_half_angle(obs, rf) -> float:
    """The largest angle (deg) from the optical axis of the observed corners, by the fitted
    refinement ``rf`` (its undistortion, principal point and focal length): 20-35 deg on the
    paper's lenses and narrow real lenses, 50-70 deg on the simulated wide lenses, the GoPro and
    the fisheye data sets."""
    q = obs.corners().reshape(-1, 2)
    q = q[np.all(np.isfinite(q), 1)]
    u = rf.model.undistort(q)
    r = np.hypot(u[:, 0] - rf.K[0, 2], u[:, 1] - rf.K[1, 2])
    f = float(np.sqrt(abs(rf.K[0, 0] * rf.K[1, 1])))
    r = r[np.isfinite(r)]
    return float(np.degrees(np.arctan(r.max() / f))) if r.size and f > 0 else 90.0


@dataclass
class Selection:
    """The outcome of :func:`select_model`: the chosen candidate's full refinement and the table."""

    refinement: object
    chosen: Candidate
    candidates: list
    criterion: str
    notes: list = field(default_factory=list)
    n_outer: int = 0   # outer corners of the extrapolation test (0: not run)
    tied: list = field(default_factory=list)  # other admissible fitted members neither it nor they beat by the margin
    n_obs: int = 0         # corners the candidates were scored on
    with_cv: bool = True   # scored by cross-validation (else the BIC)
    wide_lens: bool = False  # the wide-lens rule of :func:`choose_among`

    def table(self, n_corners) -> dict:
        """JSON data for ``diagnostics["model_selection"]``: one row per candidate."""
        rows = []
        for c in self.candidates:
            if c.heldout_sse is None and c.train_sse is None:
                continue
            row = {"model": c.name, "family": c.family, "config": dict(c.config), "coefficients": c.n_coeffs,
                   "heldout_rms_px": None if c.heldout_sse is None else float(np.sqrt(c.heldout_sse.sum() / n_corners)),
                   "train_rms_px": None if c.train_sse is None else float(np.sqrt(c.train_sse / n_corners)),
                   "one_to_one": None if c.one_to_one is None else bool(c.one_to_one.ok),
                   "fitted": c.fitted is not None, "chosen": c is self.chosen}
            if c.one_to_one is not None and not c.one_to_one.ok:
                row["rejected"] = c.one_to_one.reason
            if c.outer_sse is not None:
                row["extrapolation_rms_px"] = float(np.sqrt(c.outer_sse.sum() / self.n_outer))
            if c.note:
                row["note"] = c.note
            rows.append(row)
        return {"criterion": self.criterion, "chosen": self.chosen.name, "family": self.chosen.family,
                "config": dict(self.chosen.config), "candidates": rows, "notes": list(self.notes)}


def _better(rich, simple, n_obs, with_cv, k_se=None):
    """Is ``rich`` better than ``simple``: held-out error lower by more than ``k_se`` (default
    :data:`K_SE`) standard errors of the per-view differences (cross-validation), or a lower BIC
    (few views)?"""
    k_se = K_SE if k_se is None else k_se
    if with_cv:
        d = rich.heldout_sse - simple.heldout_sse
        return bool(d.sum() < -k_se * sum_se(d))
    n2 = 2 * n_obs

    def bic(c):
        return n2 * np.log(max(c.train_sse, 1e-300) / n2) + c.n_coeffs * np.log(n2)
    return bool(bic(rich) < bic(simple))


def _sse(c, with_cv):
    """The score the search ranks by: held-out (cross-validation) or training energy, px^2."""
    return float(c.heldout_sse.sum()) if with_cv else float(c.train_sse)


def _further(family, base, step):
    """The member one step beyond ``step`` in the direction from ``base`` to it (None at the end)."""
    nxt = dict(step)
    for k, v in step.items():
        if isinstance(v, bool) or v == base[k]:
            continue
        nxt[k] = v + (v - base[k])
        if nxt[k] < 0 or nxt[k] > RICHEST[family][k]:
            return None
        return nxt
    return None


def _move_ok(to, cur, n_obs, with_cv):
    """May the search move from ``cur`` to ``to``? To a richer member: it must be better by the
    margin (:func:`_better`); to a simpler (or equally rich) one: it must be better at all."""
    if to.n_coeffs > cur.n_coeffs:
        return _better(to, cur, n_obs, with_cv)
    return _better(to, cur, n_obs, with_cv, k_se=0.0)


def _choose(cands, n_obs, with_cv, prefer=None, prefer_first=False):
    """Among admissible candidates (e.g. each family's choice): the simplest, replaced by a richer
    one (in order of coefficients) whenever that one is better (:func:`_better`). Among equally
    many coefficients the ``prefer``-red family comes first (then the lower error);
    ``prefer_first``: the ``prefer``-red family's candidate starts, whatever its coefficients, and
    another replaces it only when better by the margin."""
    order = sorted(cands, key=lambda c: (c.n_coeffs, c.family != prefer,
                                         c.heldout_sse.sum() if c.heldout_sse is not None else c.train_sse))
    if prefer_first and any(c.family == prefer for c in order):
        first = next(c for c in order if c.family == prefer)
        order = [first] + [c for c in order if c is not first]
    cur = order[0]
    for c in order[1:]:
        if _better(c, cur, n_obs, with_cv):
            cur = c
    return cur


def _within_margin_of_best(cands, n_obs, with_cv):
    """The family's choice among its fitted members: the simplest one the member of the lowest
    held-out error does not beat by the margin (the one-standard-error rule; among equally many
    coefficients the lower error). :func:`_choose`'s chain of pairwise replacements measures each
    richer member against the current choice, so a member with a small consistent gain that is
    not the best can carry the choice up (fisheye-stereo-left: rational 2/2 over 1/1, whose
    exports are faithful where 2/2's miss); here every member is measured against the best.
    Without cross-validation: :func:`_choose`."""
    if not with_cv:
        return _choose(cands, n_obs, with_cv)
    best = min(cands, key=lambda c: _sse(c, True))
    near = [c for c in cands if c is best or not _better(best, c, n_obs, True)]
    return min(near, key=lambda c: (c.n_coeffs, _sse(c, True)))


def _final_choice(finalists, n_obs, with_cv, wide_lens):
    """The choice among the families' choices. On a wide lens the wide families' (fisheye,
    rational) choice, by parsimony between them (the fisheye first among equally many
    coefficients), stands unless the polynomial's is better by the margin: held-out views cannot
    see the image corners, where the families part (a polynomial that ties them on the boards
    extrapolates 20-100x worse there on a simulated fisheye); otherwise parsimony among all, the
    polynomial first among equals."""
    wide = [c for c in finalists if c.family != "polynomial"]
    if not (wide_lens and wide):
        return _choose(finalists, n_obs, with_cv, "polynomial")
    first = _choose(wide, n_obs, with_cv, "fisheye")
    return _choose([first] + [c for c in finalists if c.family == "polynomial"], n_obs, with_cv, first.family,
                   prefer_first=True)


def _admissible(c, obs, observed, dense=False):
    """Is candidate ``c``'s model one-to-one over the whole image? A coarse check (6000 grid
    points) while searching; ``dense`` (the full check of :func:`check_one_to_one`) for the
    final choice."""
    if c.one_to_one is None or (dense and not c.checked_dense):
        c.one_to_one = check_one_to_one(c.model, obs.image_size, observed=observed,
                                        **({} if dense else {"n_points": 6000, "n_roundtrip": 300}))
        c.checked_dense = dense
    return c.one_to_one.ok


_NOT_FITTED = OneToOne(ok=False, grid_step_px=0.0, n_points=0, outside_fraction=0.0, fold_fraction=0.0,
                       max_roundtrip_px=float("inf"), region=None, reason="its full fit failed")


# a member beyond the neighbours is fitted only when its estimate beats the choice by JUMP_SE
# standard errors (an estimate several coefficients from the fit it is scored about is biased:
# the paper's soft lens, seed 2, radial 5 + prism 1.5 SE better than radial 1 by its estimate, not
# by its fit; the mustache lens, seed 0, radial 4 11.7 SE better than radial 2) and by at least
# JUMP_FLOOR_PX2 per corner (noise-free data: the margin itself is ~0)
JUMP_SE = 3.0
JUMP_FLOOR_PX2 = 1e-12


def _far_member(at, frontier, moves, best, n_obs, with_cv):
    """A richer polynomial member beyond the fitted members' neighbours whose estimate (about
    any fitted member) beats ``best`` by :data:`JUMP_SE` (and :data:`JUMP_FLOOR_PX2`):
    ``(candidate, the fitted member it was scored about)`` with the lowest estimate, or None.
    The ladder is not convex: on a simulated mustache lens (k1 < 0 < k2) radial 3 looks worse
    than radial 2 and radial 4 1.5 % better."""
    found = None
    floor = JUMP_FLOOR_PX2 * n_obs
    for m in frontier:
        for k, e in at[m.key].items():
            if k in at or k in moves or e.n_coeffs <= best.n_coeffs or not _better(e, best, n_obs, with_cv, JUMP_SE) \
                    or not _sse(e, with_cv) < _sse(best, with_cv) - floor:
                continue
            if found is None or _sse(e, with_cv) < _sse(found[0], with_cv):
                found = (e, m)
    return found


# a member's full fit ending above this multiple of its second-order training energy is refitted
# from the closed form on its neighbour's fit
LOST_FIT = 2.0


def _train_sse(rf, n_obs) -> float:
    """A full refinement's training energy, px^2 over the ``n_obs`` corners."""
    rms = rf.diagnostics.get("rms_px")
    return float(rms) ** 2 * n_obs if rms is not None and np.isfinite(rms) else np.inf


def fit_from_anchor(obs, family, config, anchor, *, scale="auto", **refine_options):
    """``family``'s member ``config`` fitted from a fitted polynomial ``anchor`` (FullRefinement):
    its closed form on the pairs observed corner -> anchor-undistorted corner, then the full
    refinement from the anchor's K and poses. The start of the wide families: their own closed
    form from homographies alone is poor on a wide lens, and the refinement from it can end in a
    far worse minimum. A failure -> EstimationError."""
    observed = obs.corners().reshape(-1, 2)
    q = observed[np.all(np.isfinite(observed), 1)]
    template = make_model(family, centre=anchor.model.centre, scale=model_template(obs, family, config, scale).scale,
                          **config)
    m0 = fit_closed_form(q, anchor.model.undistort(q), template)
    return refine(obs, m0, anchor.K, anchor.rvecs, anchor.tvecs, **refine_options)


@staged("choosing the model", unit="fit")  # silent unless the caller (the CLI) shows progress
def select_model(obs, *, scale="auto", refine_options=None, families=("polynomial", "rational", "fisheye"),
                 base=None) -> Selection:
    """Choose and fit the distortion model of ``obs`` (see the module docstring).

    ``refine_options``: options of :func:`lenscal.methods.common.refine` (loss, centre prior,
    iterations). ``base``: an already fitted polynomial member (``(config, FullRefinement)``), to
    start from. Returns the :class:`Selection`; no admissible candidate -> EstimationError with
    the reason per family.
    """
    refine_options = dict(refine_options or {})
    V = len(obs)
    n_obs = sum(v.count for v in obs.views)
    with_cv = V >= MIN_CV_VIEWS
    fold_of, n_folds = view_folds(V)
    notes = []
    if with_cv:
        criterion = (f"leave-one-view-out cross-validation ({n_folds} folds, held-out reprojection error); the "
                     f"simplest model that the best one does not beat by {K_SE:g} standard error")
    else:
        criterion = "Bayesian information criterion on the training residuals"
        notes.append(f"{V} views are too few for cross-validation (it needs {MIN_CV_VIEWS}): "
                     f"the model was chosen by the Bayesian information criterion instead, which is less "
                     f"reliable (on the paper's simulated hard lens with 4-5 views it takes radial 1 where "
                     f"the lens needs radial 2: ~3x the field error over the image; on real lenses from 4-5 "
                     f"views its held-out error is 1.04-1.14x OpenCV's best model's, typically, and up to 13x); "
                     f"give {MIN_CV_VIEWS}+ views or force the model")
    observed = obs.corners().reshape(-1, 2)
    table = {}

    def fit(family, config, start=None):
        step(describe(family, config))
        if start is None:
            rf, _ = fit_full(obs, model_template(obs, family, config, scale), **refine_options)
        else:
            model, K, rvecs, tvecs = start
            rf = refine(obs, model, K, rvecs, tvecs, **refine_options)
        return rf

    def start_from(family, config, anchor):
        if anchor is not None:
            try:
                return fit_from_anchor(obs, family, config, anchor, scale=scale, **refine_options)
            except EstimationError:
                pass
        return fit(family, config)

    def run_family(family, config, rf):
        """The family's choice, fitted in full (None: no admissible member): a local search along
        its ladder from the fitted ``config``. At each fitted member every member is scored (second
        order about its fit); the search visits the unvisited neighbour (:func:`neighbours`) of any
        fitted member that looks better than the current choice (in the wide families also a
        simpler one not worse by the margin), simpler ones first (parsimony can only choose a
        member that was fitted), then the most promising, fits it in full from its
        estimate and scores it at its own fit; the current choice among the members fitted so far
        is :func:`_choose`'s (the simpler unless the richer is better by the margin), from their
        own scores. In the polynomial family, when no neighbour looks better, a richer member
        beyond them whose estimate beats the choice by ``JUMP_SE`` is the move
        (:func:`_far_member`). A fit that ends above :data:`LOST_FIT` times its estimate's
        energy is refitted from the closed form on its neighbour's fit (the lower one is kept).
        It stops when no such neighbour is left, or after ``MAX_STEPS`` fits; the
        family's choice is then :func:`_within_margin_of_best`'s."""
        def key(cfg):
            return (family, tuple(sorted(cfg.items())))
        def could_win(c, best):
            """May fitting the neighbour ``c`` change the choice? A richer polynomial member can
            only be chosen when its fit is better than ``best`` by the margin: it is fitted when
            its estimate is better by ``LOOK_SE``. Simpler members and the wide families' (whose
            estimates are biased: :data:`STEP_DOWN_SE`) always may."""
            if family != "polynomial" or c.n_coeffs <= best.n_coeffs:
                return True
            return _better(c, best, n_obs, with_cv, k_se=LOOK_SE)
        def from_closed_form(c, m):
            """Member ``c`` fitted from the closed form on the fitted member ``m``'s ideal corners."""
            step(describe(family, c.config))
            return fit_from_anchor(obs, family, c.config, m.fitted, scale=scale, **refine_options)
        own = {}      # member key -> its Candidate scored at its own fit
        tried = []    # every member fitted in full, admissible or not
        at = {}       # member key -> the scores of every member at that fit
        cur_rf, cur_key = rf, key(config)
        for _ in range(MAX_STEPS):
            scores = score_family(obs, cur_rf, family, fold_of, n_folds, with_cv)
            scores[cur_key].fitted, scores[cur_key].model = cur_rf, cur_rf.model
            at[cur_key] = scores
            table.update({k: c for k, c in scores.items() if k not in own})
            if _admissible(scores[cur_key], obs, observed):
                own[cur_key] = table[cur_key] = scores[cur_key]
            tried.append(scores[cur_key])
            if not own and family == "polynomial":
                return None
            # (a wide family whose members fitted so far all fold searches on from them: a simpler
            # member may not fold; the division model 0/1 where rational 1/2 folds in the corners)
            frontier = list(own.values()) or tried
            best = _choose(frontier, n_obs, with_cv)
            # the unvisited neighbours of every member fitted so far, each scored about the fit it
            # neighbours (the lowest estimate when several); one that is not one-to-one is replaced
            # by the next member in the same direction (a member may fold where the next does not)
            moves = {}
            for m in frontier:
                here = at[m.key]
                for c in neighbours(family, m.config):
                    for step_out in range(3):
                        k = key(c)
                        if k not in here or k in at:
                            break
                        e = here[k]
                        ok = _admissible(e, obs, observed)
                        # in the wide families the neighbour itself is a move even when its estimate
                        # is not one-to-one (its own fit may well be: the division model's estimate
                        # about rational 1/2 puts its pole inside the image corner, its fit does
                        # not); only its own fit is admitted (below)
                        if ok or (step_out == 0 and family != "polynomial"):
                            if k not in moves or _sse(e, with_cv) < _sse(moves[k][0], with_cv):
                                moves[k] = (e, m)
                        if ok:
                            break
                        c = _further(family, m.config, c)
                        if c is None:
                            break
            # better at all; in the wide families also simpler and not worse by the margin: their
            # base members are richer than many lenses need (the polynomial's is the paper's model,
            # which it leaves only for a member that looks better: at high noise on the paper's hard
            # lens the simpler radial 1 is within the margin and 20 % worse over the image)
            looks = [(c, m) for c, m in moves.values()
                     if (_better(c, best, n_obs, with_cv, k_se=0.0) and could_win(c, best))
                     or (family != "polynomial" and c.n_coeffs < best.n_coeffs
                         and not _better(best, c, n_obs, with_cv, k_se=STEP_DOWN_SE.get(family)))]
            looks.sort(key=lambda cm: (cm[0].n_coeffs > best.n_coeffs, _sse(cm[0], with_cv)))  # simpler first
            if family == "polynomial" and not looks:  # no neighbour looks better: a member beyond them
                jump = _far_member(at, frontier, moves, best, n_obs, with_cv)
                if jump is not None and _admissible(jump[0], obs, observed):
                    looks = [jump]
            visited = None
            for c, m in looks:
                try:  # fit the neighbour in full from its second-order estimate about its fitted neighbour
                    rf_c = fit(family, c.config, start=(c.model, c.start_K, m.fitted.rvecs, m.fitted.tvecs))
                    sse_c = _train_sse(rf_c, n_obs)
                    if sse_c > LOST_FIT * max(c.train_sse, 1e-300):
                        # ended far above its own estimate: a far minimum (simulated equisolid fisheye,
                        # fisheye radial 3 from radial 3 + tangential: 21 px RMS for an estimate of
                        # 0.22); the closed form on the neighbour's fit is the other start
                        try:
                            rf_a = from_closed_form(c, m)
                        except EstimationError:
                            rf_a = None
                        if rf_a is not None and _train_sse(rf_a, n_obs) < sse_c:
                            rf_c = rf_a
                            c.note = (f"its fit from its second-order estimate ended at {np.sqrt(sse_c / n_obs):.3g} "
                                      f"px RMS: refitted from the closed form on {m.name}'s fit")
                except EstimationError as e:
                    try:  # an estimate beyond the corners' reach: from the closed form on the neighbour's fit
                        rf_c = from_closed_form(c, m)
                    except EstimationError:
                        c.note = f"its full fit failed: {e}"
                        c.one_to_one = _NOT_FITTED
                        at[c.key] = {}
                        continue
                visited = (c.key, rf_c)
                break
            if visited is None:
                break
            cur_key, cur_rf = visited
        members[family] = list(own.values())
        return _within_margin_of_best(list(own.values()), n_obs, with_cv) if own else None

    members = {}  # family -> its members fitted in full (admissible)
    reasons = {}
    chosen = {}
    if "polynomial" in families:
        config, rf = base if base is not None else (BASE_MEMBER["polynomial"], fit("polynomial", BASE_MEMBER["polynomial"]))
        chosen["polynomial"] = run_family("polynomial", config, rf)
    wide = [f for f in families if f != "polynomial"]
    poly = chosen.get("polynomial")
    wide_lens = poly is None or data_half_angle(obs, poly.fitted) >= WIDE_HALF_ANGLE
    if poly is not None and poly.config["radial"] < WIDE_RADIAL and not wide_lens:
        wide = []
    anchor = poly.fitted if poly is not None else None
    for family in wide:
        try:
            chosen[family] = run_family(family, BASE_MEMBER[family], start_from(family, BASE_MEMBER[family], anchor))
        except EstimationError as e:
            reasons[family] = f"its fit failed: {e}"
            chosen[family] = None
    for family, c in chosen.items():
        if c is None and family not in reasons:
            bad = [t for t in table.values() if t.family == family and t.one_to_one is not None and not t.one_to_one.ok]
            reasons[family] = ("no member is one-to-one over the image" +
                               (f" (e.g. {bad[0].name}: {bad[0].one_to_one.reason})" if bad else ""))
    finalists = [c for c in chosen.values() if c is not None]
    while finalists:
        pick = _final_choice(finalists, n_obs, with_cv, wide_lens)
        if _admissible(pick, obs, observed, dense=True):
            break
        reasons[pick.family] = f"{pick.name}: {pick.one_to_one.reason}"
        finalists = [c for c in finalists if c is not pick]
    if not finalists:
        raise EstimationError("no candidate model is valid: " + "; ".join(f"{f}: {r}" for f, r in reasons.items()))
    n_outer = 0
    if wide_lens and with_cv:
        pick, n_outer = _extrapolation_tie_break(obs, pick, members, n_obs, refine_options, observed, notes)
    for f, r in reasons.items():
        notes.append(f"{f} family: {r}")
    tied = tied_with(pick, table.values(), n_obs, with_cv)
    return Selection(refinement=pick.fitted, chosen=pick, candidates=list(table.values()), criterion=criterion,
                     notes=notes, n_outer=n_outer, tied=tied, n_obs=n_obs, with_cv=with_cv, wide_lens=wide_lens)


def tied_with(pick, cands, n_obs, with_cv):
    """The admissible fitted candidates other than ``pick`` that neither it nor they beat by the margin."""
    return [c for c in cands if c is not pick and c.fitted is not None and c.one_to_one is not None
            and c.one_to_one.ok and not _better(pick, c, n_obs, with_cv) and not _better(c, pick, n_obs, with_cv)]


def choose_among(cands, n_obs, with_cv, wide_lens):
    """The selection's rule over fitted candidates ``cands``: each family's choice (the simplest its
    best member does not beat by the margin), then the choice among the families' (on a wide lens
    the wide families' stands unless the polynomial's is better by the margin). The extrapolation
    tie-break among tied wide members is not re-run (it refits)."""
    finalists = []
    for family in dict.fromkeys(c.family for c in cands):
        finalists.append(_within_margin_of_best([c for c in cands if c.family == family], n_obs, with_cv))
    return _final_choice(finalists, n_obs, with_cv, wide_lens)


def prefer_extrapolating(pick, cands, n_obs, with_cv):
    """On a wide lens, the extrapolation tie-break's rule over what it already scored: among
    ``pick`` and the wide-family members of ``cands`` it does not beat by the margin that hold
    outer-corner energies (``outer_sse``), the simplest unless another predicts the outer corners
    better by the margin; ``pick`` when fewer than two hold them (nothing is refitted)."""
    tied = [c for c in _wide_tied(pick, cands, n_obs, with_cv) if c.outer_sse is not None]
    if len(tied) < 2:
        return pick
    return _extrapolates_best(sorted(tied, key=lambda c: (c.n_coeffs, _sse(c, with_cv))))


def is_one_to_one(c, obs) -> bool:
    """The dense one-to-one check of candidate ``c`` (as for the selection's pick), cached in it."""
    return _admissible(c, obs, obs.corners().reshape(-1, 2), dense=True)


MAX_TIED = 5  # the extrapolation test refits at most this many tied members (the simplest)


def _extrapolation_tie_break(obs, pick, members, n_obs, refine_options, observed, notes):
    """On a wide lens: among the wide families' fitted members that the cross-validation does not
    rank below ``pick`` by the margin (the :data:`MAX_TIED` simplest), the one extrapolating best
    to the outer corners (:func:`lenscal.methods.extrapolation.outer_energies`): the simplest
    unless another predicts them better by the margin (the lowest energy alone took fisheye
    radial 1 for a division lens's rational 0/1 on noise). Returns ``(candidate, outer corners)``."""
    tied = _wide_tied(pick, [c for cs in members.values() for c in cs], n_obs, True)
    tied = sorted(tied, key=lambda c: (c.n_coeffs, c.heldout_sse.sum()))[:MAX_TIED]
    if pick not in tied:
        tied[-1] = pick
    if len(tied) < 2:
        return pick, 0
    test = outer_energies(obs, [c.fitted for c in tied], refine_options)
    if test is None:
        return pick, 0
    energies, n_outer = test
    scored = []
    for c, e in zip(tied, energies):
        if e is not None:
            c.outer_sse = e
            scored.append(c)
    if len(scored) < 2:
        return pick, 0
    cur = _extrapolates_best(scored)
    if cur is not pick and not _admissible(cur, obs, observed, dense=True):
        cur = pick

    def rms(c):
        return f"{np.sqrt(c.outer_sse.sum() / n_outer):.4f} px" if c.outer_sse is not None else "not scored"
    notes.append(f"{len(scored)} wide-angle models predict held-out views within the margin: refitted on the "
                 f"corners within the {INNER_QUANTILE:.0%} quantile of the radius, the one that predicts the "
                 f"{n_outer} outer corners best (the simplest unless another is better by the margin) is chosen: "
                 f"{cur.name} ({rms(cur)})" + ("" if cur is pick else f"; cross-validation alone: {pick.name} "
                                                                     f"({rms(pick)})"))
    return cur, n_outer


def _wide_tied(pick, cands, n_obs, with_cv):
    """``pick`` and the wide-family members of ``cands`` it does not beat by the margin."""
    tied = [c for c in cands if c.family != "polynomial" and (c is pick or not _better(pick, c, n_obs, with_cv))]
    return tied if pick in tied else tied + [pick]


def _extrapolates_best(scored):
    """Of ``scored`` (simplest first, each with ``outer_sse``): the simplest, replaced by one that
    predicts the outer corners better by the margin (:func:`_outer_better`)."""
    cur = scored[0]
    for c in scored[1:]:
        if _outer_better(c.outer_sse, cur.outer_sse):
            cur = c
    return cur


def _outer_better(new, cur) -> bool:
    """Do the outer-corner energies ``new`` (V',) px^2 beat ``cur`` by the margin? A model that
    reaches every outer corner beats one that does not (inf: a corner beyond its reach); of two
    that do not, neither beats the other."""
    reach_new, reach_cur = bool(np.isfinite(new).all()), bool(np.isfinite(cur).all())
    if not (reach_new and reach_cur):
        return reach_new and not reach_cur
    d = new - cur
    return bool(d.sum() < -K_SE * sum_se(d))


def check_support(obs, rf, family, config) -> str | None:
    """For a forced model: a warning when its extra coefficients make held-out views worse, i.e. a
    simpler member of the family nested in ``config`` predicts them better by more than the
    standard error of the per-view differences (the data do not support them), else None."""
    V = len(obs)
    if V < MIN_SUPPORT_VIEWS:
        return None
    fold_of, n_folds = view_folds(V)
    try:
        scores = score_family(obs, rf, family, fold_of, n_folds, True)
    except (EstimationError, np.linalg.LinAlgError):
        return None
    key = (family, tuple(sorted(make_model(family, centre=rf.model.centre, scale=rf.model.scale,
                                           **config).config.items())))
    if key not in scores:
        return None
    mine = scores[key]
    nested = [c for c in scores.values() if set(c.model.param_names) < set(mine.model.param_names)]
    if not nested:
        return None
    best = min(nested, key=lambda c: c.heldout_sse.sum())
    d = mine.heldout_sse - best.heldout_sse
    if not d.sum() > sum_se(d):
        return None
    N = sum(v.count for v in obs.views)
    rms = lambda c: float(np.sqrt(c.heldout_sse.sum() / N))  # noqa: E731
    return (f"the data do not support all {mine.n_coeffs} coefficients of {describe(family, config)}: held-out "
            f"views are predicted better by {best.name} ({best.n_coeffs}; held-out RMS {rms(best):.4f} vs "
            f"{rms(mine):.4f} px, {n_folds}-fold cross-validation)")
