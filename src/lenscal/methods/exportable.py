"""Choosing the model among those a file format carries (hmldc's ``exportable="opencv"|"ros"``).

lenscal's families are closed form in the undistort direction with their own centre; OpenCV's and
ROS's models are distort-direction polynomials about the principal point, so an export is a fit
(:func:`lenscal.export.best_conversion`) and may not reproduce the model: a residual field never,
thin-prism terms (which pull lenscal's centre away from the principal point) rarely, ROS has no
thin prism at all. A user who needs the file asks for it: the chosen model is then the selection's
choice when its export is *faithful* (inside the boards' hull to 0.1 px RMS and 0.5 px max, the
export's own rule), else the selection's rule (:func:`lenscal.methods.select.choose_among`; on a
wide lens the extrapolation scores the selection already holds decide among tied members,
:func:`lenscal.methods.select.prefer_extrapolating`) over the fitted one-to-one members left once
each unfaithful choice is set aside, one conversion per try (at most :data:`MAX_TRIES`); then,
when none of those is carried and the selection did not fit it, :data:`FALLBACK` (fisheye radial 3
without tangential terms), fitted from the pick and scored at its own fit, its held-out error
beside the pick's in the note. When none is carried faithfully, the selection's choice stays, with
a warning. The calibration's final fit (after the outlier pass) is
checked again when that pass changed it (``record["final"]``).
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..errors import EstimationError
from .common import finish
from .candidates import score_family, view_folds
from .select import choose_among, fit_from_anchor, is_one_to_one, prefer_extrapolating, tied_with

__all__ = ["FORMATS", "MAX_TRIES", "FALLBACK", "restrict_selection", "choose_exportable", "conversion_of", "exportable_note",
           "final_check"]

FORMATS = ("opencv", "ros")
# conversions tried at most (each 0.7-7 s on the real files): members a format cannot carry tend to
# fail alike (a simulated 136-degree fisheye: all 18 fitted members 0.23-0.27 px RMS for ROS)
MAX_TRIES = 5
# fitted (from the selection's pick) and tried when none of the selection's members is carried: a
# radially symmetric member without decentring terms, which converts to OpenCV's models to 0.002-0.010
# px RMS on the narrow real sets (bouguet, opencsp, opencv-stereo) where every member the
# selection fits carries tangential or thin-prism terms that do not convert
FALLBACK = ("fisheye", {"radial": 3, "tangential": False})


def conversion_of(obs, rf, fmt):
    """The conversion ``lenscal export --format fmt`` would write for refinement ``rf`` on ``obs``
    (:func:`lenscal.export.best_conversion`), or the error message when none can be fitted."""
    from ..export import best_conversion
    calib = finish(obs, rf.model, rf.K, rf.rvecs, rf.tvecs, "hmldc", {}, {}, time.perf_counter())
    try:
        return best_conversion(calib, fmt)[0]
    except EstimationError as e:
        return str(e)


def final_check(obs, rf, fmt, name):
    """``(row, warning)`` for the fit ``rf`` (of model ``name``) the calibration returns: its
    conversion as :func:`choose_exportable` records one, and a warning when ``fmt`` does not carry
    it (None when it does)."""
    conv = conversion_of(obs, rf, fmt)
    row = _row(name, conv)
    if row["faithful"]:
        return row, None
    what = row["reason"] if "reason" in row else f"{row['rms_px']:.3g} px RMS, up to {row['max_px']:.3g} px"
    return row, f"the {fmt} format does not carry the {name} model faithfully ({what})"


def _row(name, conv):
    if isinstance(conv, str):
        return {"model": name, "faithful": False, "reason": conv}
    rms, mx = conv.region_errors
    return {"model": name, "faithful": conv.faithful, "written_as": conv.label, "rms_px": float(rms),
            "max_px": float(mx), "fitted_over": conv.region}


def choose_exportable(obs, sel, fmt, refine_options=None, scale="auto"):
    """``(candidate, record)``: the selection ``sel``'s candidate that ``fmt`` carries faithfully
    (see the module docstring) and the record for ``diagnostics["model_selection"]["exportable"]``
    (each member tried, in order, with its conversion error; ``found`` False when none).
    ``refine_options``, ``scale``: the selection's fit options, for :data:`FALLBACK` (None: no
    fallback)."""
    tried = []

    def faithful(c):
        conv = conversion_of(obs, c.fitted, fmt)
        tried.append(_row(c.name, conv))
        return not isinstance(conv, str) and conv.faithful

    record = {"format": fmt, "tried": tried, "found": True}
    if faithful(sel.chosen):
        return sel.chosen, record
    pool = [c for c in sel.candidates if c.fitted is not None and c is not sel.chosen
            and (c.one_to_one is None or c.one_to_one.ok)]
    record["pool"] = len(pool)
    while pool and len(tried) < MAX_TRIES:
        c = choose_among(pool, sel.n_obs, sel.with_cv, sel.wide_lens)
        if sel.wide_lens and sel.with_cv:
            c = prefer_extrapolating(c, pool, sel.n_obs, sel.with_cv)
        pool.remove(c)
        if is_one_to_one(c, obs) and faithful(c):
            return c, record
    fallback = _fallback(obs, sel, fmt, refine_options, scale)
    if fallback is not None and faithful(fallback):
        record["fitted_for_the_format"] = fallback.name
        for key, c in (("heldout_rms_px", fallback), ("choice_heldout_rms_px", sel.chosen)):
            record[key] = None if c.heldout_sse is None else float(np.sqrt(c.heldout_sse.sum() / sel.n_obs))
        return fallback, record
    record["found"] = False
    return sel.chosen, record


def _fallback(obs, sel, fmt, refine_options, scale):
    """:data:`FALLBACK` fitted from the selection's pick and scored at its own fit (its held-out
    energies as the selection's members'), when the selection did not fit it; None when it was
    fitted, when its fit fails or when it is not one-to-one."""
    family, config = FALLBACK
    if refine_options is None or any(c.family == family and c.config == config and c.fitted is not None
                                     for c in sel.candidates):
        return None
    try:
        rf = fit_from_anchor(obs, family, config, sel.chosen.fitted, scale=scale, **refine_options)
    except EstimationError:
        return None
    fold_of, n_folds = view_folds(len(obs))
    scored = score_family(obs, rf, family, fold_of, n_folds, sel.with_cv)
    c = next(c for c in scored.values() if c.config == config)
    c.fitted, c.model = rf, rf.model
    c.note = f"fitted for the {fmt} format (the selection had not)"
    return c if is_one_to_one(c, obs) else None


def exportable_note(record, chosen_name, first_name) -> str | None:
    """One line on what the format restriction did (None: the selection's choice is carried)."""
    fmt = record["format"]
    if not record["found"]:
        closest = min((r for r in record["tried"] if "rms_px" in r), key=lambda r: r["rms_px"], default=None)
        extra = f" (the closest: {closest['model']}, {closest['rms_px']:.3g} px RMS)" if closest else ""
        n = len(record["tried"])
        what = "the only fitted model is not" if n == 1 and record.get("pool") == 0 else \
            f"none of the {n} models tried is"
        return (f"{what} carried faithfully by the {fmt} format{extra}: the choice stays {chosen_name} and its "
                f"{fmt} export will carry a WARNING")
    if chosen_name == first_name:
        return None
    if record.get("fitted_for_the_format"):
        n = len(record["tried"]) - 1
        what = (f"the only model the selection fitted, {first_name}, is not carried by the {fmt} format" if n == 1
                else f"the {fmt} format carries none of the {n} models the selection fitted and tried (from "
                     f"{first_name})")
        a, b = record.get("heldout_rms_px"), record.get("choice_heldout_rms_px")
        cost = f" (held-out RMS {a:.4g} px against {b:.4g} px)" if a is not None and b is not None else ""
        return f"{what}; {chosen_name}, fitted for it, is carried and chosen{cost}"
    return (f"the {fmt} format does not carry {first_name} faithfully: {chosen_name} chosen instead (the "
            f"selection's rule over the models it carries; {len(record['tried'])} tried)")


def restrict_selection(obs, sel, fmt, refine_options=None, scale="auto"):
    """``(Selection, record)``: ``sel`` with its choice replaced by :func:`choose_exportable`'s (its
    tied members recomputed about it; a member fitted for the format added to the candidates) and
    the note of :func:`exportable_note` added."""
    first = sel.chosen
    chosen, record = choose_exportable(obs, sel, fmt, refine_options, scale)
    note = exportable_note(record, chosen.name, first.name)
    notes = sel.notes if note is None else [*sel.notes, note]
    if chosen is first:
        return dataclasses.replace(sel, notes=notes), record
    candidates = sel.candidates if any(c is chosen for c in sel.candidates) else \
        [c for c in sel.candidates if c.key != chosen.key] + [chosen]
    return dataclasses.replace(sel, refinement=chosen.fitted, chosen=chosen, notes=notes, candidates=candidates,
                               tied=tied_with(chosen, candidates, sel.n_obs, sel.with_cv)), record
