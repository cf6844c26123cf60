"""The report page: one self-contained HTML document (inline style sheet, figures as ``data:``
URIs, no script, no external resource), section by section."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from .._io import write_atomic
from .._runtime import stage
from ..calibration import Calibration
from ..errors import EstimationError, InputError, LenscalError
from ..models import OpenCVModel, PolynomialModel, SplineModel
from ..models.one_to_one import check_one_to_one, field_of_view_warning
from ..methods.spread import spread_line
from ..evaluation.coverage import MIN_REGION_FILL, REGION_NAMES, coverage_advice, image_coverage
from ..observations import Observations
from .analysis import (_cells, _check_inputs, _corner_effects, _exaggeration, _get, _has_K, _image_paths, _meaning,
                       _metrics, _residuals, _rms, _safe, _stack, _stride, _uncertainty, _view_for_path)
from .figures import (_TEST_COLOUR, _TRAIN_COLOUR, _fig_corr, _fig_coverage, _fig_distortion, _fig_field_std,
                      _map_grid, _spread_map_html,
                      _fig_html, _fig_image_pair, _fig_map, _fig_residual_views, _fig_residuals_overall, _fig_truth_field,
                      _fig_view_bars)
from .markup import _esc, _f, _isnum, _note, _ordinal, _table

__all__ = ["make_report", "write_report", "SECTIONS"]


SECTIONS = (("summary", "Summary"), ("coverage", "Coverage of the image"), ("residuals", "Residuals"),
            ("distortion", "Distortion field"), ("uncertainty", "Field uncertainty"), ("model", "Model choice"), ("views", "Per-view errors"),
            ("metrics", "Train / test metrics"), ("parameters", "Parameters and uncertainty"),
            ("exports", "Exports"), ("images", "Undistorted images"))


_MAX_SMALL_MULTIPLES = 48


def _images_section(calib, paths, notes, obs_sets):
    parts = []
    try:
        from ..remap import undistort_image, undistort_maps
    except ImportError as e:
        return _note(f"undistortion of images is not available in this installation ({_esc(e)})")
    try:
        from ..images import read_image
    except ImportError:
        read_image = None
    for n in notes:
        parts.append(_note(_esc(n)))
    maps = None
    for p in paths:
        try:
            if read_image is not None:
                img = read_image(p)
            else:
                import cv2
                img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
                if img is None:
                    raise InputError(f"image '{p}' cannot be read")
        except (LenscalError, OSError, ValueError) as e:
            parts.append(_note(f"skipped {_esc(p.name)}: {_esc(e)}"))
            continue
        if (img.shape[1], img.shape[0]) != tuple(calib.image_size):
            parts.append(_note(f"skipped {_esc(p.name)}: it is {img.shape[1]}x{img.shape[0]} px, the model is "
                               f"for {calib.image_size[0]}x{calib.image_size[1]} px images"))
            continue
        try:
            if maps is None:
                maps = undistort_maps(calib)
            und = undistort_image(img, maps)
        except (LenscalError, ValueError) as e:
            parts.append(_note(f"could not undistort {_esc(p.name)}: {_esc(e)}"))
            continue
        label, view = _view_for_path(p, obs_sets)
        parts.append(_fig_html(_fig_image_pair(calib, img, und, view, maps), f"{p.name} undistorted",
                               f"<b>{_esc(p.name)}</b>{' (' + label + ' view)' if label else ''}: captured (left) "
                               f"and undistorted with the model (right; output camera = the model's K, "
                               f"{100 * maps.valid_fraction:.1f}% of output pixels have a source in the image)"
                               + ("; dots: detected corners and their undistorted positions" if view else "")))
    if not parts:
        parts.append(_note("no image could be shown"))
    return "".join(parts)


_CSS = """
body{font:14px/1.45 -apple-system,"Segoe UI",Roboto,"DejaVu Sans",Arial,sans-serif;color:#222;margin:0;
background:#f6f7f9}
main{max-width:1180px;margin:0 auto;padding:18px 24px 60px;background:#fff}
h1{font-size:24px;margin:8px 0 4px}h2{font-size:19px;margin:34px 0 8px;padding-top:8px;border-top:2px solid #dde}
h3{font-size:15px;margin:18px 0 6px}
nav{font-size:13px;margin:6px 0 14px}nav a{margin-right:12px;color:#1f4e99;text-decoration:none}
table{border-collapse:collapse;margin:8px 0 12px;font-size:13px}
th,td{border:1px solid #d4d7dd;padding:3px 8px;text-align:right;vertical-align:top}
th{background:#eef0f4;font-weight:600}td.l,th.l{text-align:left}
table.kv td:first-child{background:#f3f4f7;font-weight:600}
table.wide{width:100%}
figure{margin:10px 0 16px}figure img{max-width:100%;height:auto;border:1px solid #e2e4e8}
figcaption{font-size:12.5px;color:#444;max-width:1000px}
.tiles{display:flex;flex-wrap:wrap;gap:10px;margin:10px 0}
.tile{border:1px solid #d4d7dd;border-radius:6px;padding:6px 12px;min-width:150px;background:#fafbfc}
.tile .v{font-size:20px;font-weight:600;overflow-wrap:anywhere}.tile .k{font-size:12px;color:#555}
.note{color:#444;font-size:13px}.warn{color:#8a4b00;background:#fff4e0;border-left:4px solid #f0a030;padding:4px 10px}
.meta{color:#555;font-size:13px}.bad{color:#b00000;font-weight:600}
.scroll{max-height:520px;overflow:auto;width:fit-content;max-width:100%;border:1px solid #e2e4e8}
.scroll table{margin:0}
*,*::before,*::after{box-sizing:border-box}
.tw{max-width:100%;overflow-x:auto;margin:8px 0 12px}.tw table{margin:0}.scroll .tw{overflow:visible;margin:0}
h1,h2,h3,p,figcaption,nav{overflow-wrap:anywhere}
@media (max-width:640px){main{padding:10px 10px 40px}h1{font-size:20px}.tile{min-width:0;flex:1 1 120px}
th,td{padding:3px 5px}}
"""


def _tile(value, key):
    return f'<div class="tile"><div class="v">{value}</div><div class="k">{key}</div></div>'


class _Ctx:
    """Everything the sections share: inputs, metrics, residuals, uncertainty, and the warnings
    the sections raise (shown in the summary)."""

    def __init__(self, calib, obs, test, truth):
        self.calib, self.obs, self.test, self.truth = calib, obs, test, truth
        self.size = tuple(int(v) for v in calib.image_size)
        self.model = calib.distortion
        self.diag = calib.diagnostics if isinstance(calib.diagnostics, dict) else {}
        self.warnings = [x for x in self.diag.get("warnings", []) if isinstance(x, str)]
        self.m_train, self.notes_train = _metrics(calib, obs, truth, obs)
        self.m_test, self.notes_test = _metrics(calib, test, truth, obs) if test is not None else (None, [])
        self.res_train, self.pose_source = _residuals(calib, obs, self.m_train)
        self.res_test = _residuals(calib, test, self.m_test)[0] if test is not None else {}
        self.unc = _uncertainty(calib)
        self.facts = {}  # numbers a section found that the summary shows

    def sets(self):
        """(label, observations, metrics, residuals) of train and, when given, test."""
        out = [("train", self.obs, self.m_train, self.res_train)]
        if self.test is not None:
            out.append(("test", self.test, self.m_test, self.res_test))
        return out


def _section_coverage(c):
    from ..evaluation import training_region
    w, h = c.size
    obs = c.obs
    fig, counts = _fig_coverage(obs, c.test, c.size)
    try:
        hull = training_region(obs)
        x, y = hull[:, 0], hull[:, 1]
        hull_frac = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / (w * h)
    except InputError:
        hull_frac = 0.0
    c.facts["hull_fraction"] = hull_frac
    nxc, nyc = _cells(c.size)
    n_corners = sum(v.count for v in obs.views)
    corner_cells = [counts[0, 0], counts[-1, 0], counts[0, -1], counts[-1, -1]]
    out = _fig_html(fig, "coverage of the image by the training boards",
                    "Left: every detected corner of every training view (one colour per view) with each view's "
                    "convex hull; dashed: test views; black: hull of all training corners. "
                    f"Right: training corners per cell of a {nxc}x{nyc} grid.")
    cov = image_coverage(obs)
    reach = ", ".join(f"{n} {_f(d, '.0f')}" for n, d in cov["reach_px"].items())
    out += _table(["coverage", "value"], [
        ["image area inside the hull of all training corners", f"{100 * hull_frac:.1f}%"],
        [f"cells ({nxc}x{nyc}) holding at least one corner", f"{100 * float((counts > 0).mean()):.1f}%"],
        ["cells along the image border holding corners (corners there)",
         f"{100 * cov['outer_band']['filled_fraction']:.1f}% ({cov['outer_band']['corners']})"],
        ["corner cells of the image holding corners", f"{sum(int(k > 0) for k in corner_cells)} of 4"],
        ["distance px from each image corner to the nearest detected corner", reach],
        ["training corners (detected / board points x views)", f"{n_corners} / {obs.board.size * len(obs)}"]])
    rows = [[_esc(REGION_NAMES[i][j]) + f": {100 * cov['regions'][REGION_NAMES[i][j]]:.0f}%" for j in range(3)]
            for i in range(3)]
    out += _note("Cells holding corners per ninth of the image (a region under "
                 f"{100 * MIN_REGION_FILL:.0f}% lacks corners):")
    out += _table(["left", "middle", "right"], rows, left=(0, 1, 2))
    if cov["lacking"]:
        out += _note("<b>" + _esc(coverage_advice(cov)) + "</b>")
        c.warnings.append(coverage_advice(cov))
    if hull_frac < 0.5:
        c.warnings.append(f"the training boards cover only {100 * hull_frac:.0f}% of the image: the distortion "
                          "outside is extrapolated")
    return out


def _section_residuals(c):
    size = c.size
    r_all = np.concatenate([_stack(res)[1] for _, _, _, res in c.sets()])
    exag, ref_px = _exaggeration(r_all, size, 0.04)
    colours = {"train": _TRAIN_COLOUR, "test": _TEST_COLOUR}
    sets = [(label, res, colours[label]) for label, _, _, res in c.sets()]
    how = ("each view's pose estimated from the view itself with the calibrated K and distortion (PnP on the "
           "undistorted corners, then refined on the distorted reprojection error: the poses behind e_d)"
           if c.pose_source == "pose" else
           "a homography per view fitted to its undistorted corners (there is no usable K)")
    out = _note(f"Residual = observed corner &minus; re-projected board point <i>D</i>(K [R|t] p), in distorted "
                f"(captured-image) pixels, with {how}. Arrows are exaggerated <b>x{exag:g}</b> "
                f"(reference arrow: {ref_px:g} px).")
    board = c.obs.board
    n_views = sum(len(o) for _, o, _, _ in c.sets())
    s_all, keep_all = _stride(board, n_views, 6000)
    thin = f" (arrows: every {_ordinal(s_all)} corner along rows and columns)" if s_all > 1 else ""
    marks = np.array([q for _, _, q in c.outliers]).reshape(-1, 2)
    marked = (f" Red crosses: the {len(marks)} corners the fit set aside as outliers (not in any number of this "
              "report)." if len(marks) else "")
    out += _fig_html(_fig_residuals_overall(sets, size, exag, ref_px, c.model.centre, keep_all, marks=marks),
                     "residual vectors",
                     f"Residual vectors of all corners{thin}, and their radial component against the distance "
                     "from the distortion centre: a systematic trend away from 0 means the radial model is of too "
                     f"low an order or the centre is off.{marked}")
    if c.outliers:
        out += _outlier_table(c)
    entries = [(n, label, q, r) for label, _, _, res in c.sets() for n, (q, r) in res.items()]
    shown = entries
    if len(entries) > _MAX_SMALL_MULTIPLES:
        shown = sorted(entries, key=lambda e: -(_rms(e[3]) or 0))[:_MAX_SMALL_MULTIPLES]
        out += _note(f"{len(entries)} views: the {_MAX_SMALL_MULTIPLES} with the largest RMS are shown.")
    exag_v, ref_v = _exaggeration(r_all, size, 0.10)
    s_view, keep_view = _stride(board, 1, 150)
    thin = f"; arrows for every {_ordinal(s_view)} corner along rows and columns" if s_view > 1 else ""
    out += _fig_html(_fig_residual_views(shown, size, exag_v, ref_v, keep_view), "residuals per view",
                     f"Residuals per view (blue: train, orange: test{thin}), arrows exaggerated <b>x{exag_v:g}</b> "
                     f"(a {ref_v:g} px residual is drawn {ref_v * exag_v:.0f} image pixels long); title: the view "
                     "and its RMS.")
    return out


def _outlier_table(c):
    listed = {(r["view"], r["corner"]): r["residual_px"] for r in c.diag.get("outliers", [])}
    cols = c.obs.board.cols
    rows = sorted(c.outliers, key=lambda o: -listed.get((o[0], o[1]), 0.0))
    shown = [[_esc(n), f"{k} (row {k // cols}, col {k % cols})", f"({q[0]:.1f}, {q[1]:.1f})",
              _f(listed.get((n, k)), ".2f")] for n, k, q in rows[:12]]
    out = _note(f"{len(rows)} corners set aside as outliers (residual beyond the outlier threshold of their view; "
                "<code>--outliers keep</code> fits them)" + (f"; the {len(shown)} largest:" if len(rows) > 12 else ":"))
    return out + _table(["view", "corner", "observed px", "residual px"], shown, left=(0, 1))


def _section_distortion(c):
    w, h = c.size
    m, unc = c.model, c.unc
    fig, st = _fig_distortion(c.calib, c.size, unc)
    c.facts["max_distortion"] = st.get("max")
    out = _note(f"Displacement <i>U</i>(q) &minus; q from a captured pixel q to its ideal (undistorted) pixel, over "
                f"the whole {w}x{h} image ({_esc(m.name)} model, closed form in the {_esc(m.closed_form)} "
                f"direction). Contours: magnitude in px; arrows: the displacement, x{st.get('arrow_scale', 1):g}."
                + (f" The colour scale stops at {st['scale_top']:.3g} px, the 95th percentile (the largest is "
                   f"{st['max']:.3g} px: towards the edge of a wide lens's field of view the displacement grows "
                   f"without bound)." if _isnum(st.get("scale_top")) and st["scale_top"] < st["max"] else ""))
    out += _fig_html(fig, "distortion field",
                     "Distortion magnitude (contours, px) and displacement arrows; green +: distortion centre "
                     "(with its 3&sigma; ellipse when the uncertainty is known), x: image centre, circle: "
                     "principal point of K; grey: pixels where the model has no ray (beyond its field of view) "
                     "or cannot be inverted.")
    rows = [["largest displacement in the image", _f(st.get("max"), ".4g", "px")],
            ["largest at an image corner", _f(st.get("corner"), ".4g", "px")],
            ["mean over the image", _f(st.get("mean"), ".4g", "px")]]
    off = m.centre - np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    su, sv = unc["std"].get("u0"), unc["std"].get("v0")
    known = _isnum(su) and _isnum(sv) and su > 0 and sv > 0
    rows.append(["distortion centre (u0, v0)", f"({m.centre[0]:.2f}, {m.centre[1]:.2f})&nbsp;px"
                 + (f" &plusmn; ({su:.2g}, {sv:.2g})" if known else "")])
    rows.append(["offset from the image centre", f"({off[0]:+.2f}, {off[1]:+.2f})&nbsp;px, |&middot;| = "
                 f"{np.hypot(*off):.2f}&nbsp;px" + (f" = {np.hypot(off[0] / su, off[1] / sv):.1f}&nbsp;&sigma;"
                                                     if known else "")])
    if _has_K(c.calib):
        dpp = m.centre - np.asarray(c.calib.camera_matrix)[:2, 2]
        rows.append(["offset from the principal point (cx, cy)", f"({dpp[0]:+.2f}, {dpp[1]:+.2f})&nbsp;px"])
    if st.get("failed") and m.closed_form == "undistort":  # its own rule: no ray there
        rows.append(["grid pixels with no ray (beyond the model's field of view; grey in the figure)",
                     f"{st['failed']} of {st['points']}"])
        if not any(w.startswith("the model has no ray") for w in c.warnings):  # e.g. a model file of another method
            c.warnings.extend(w for w in [field_of_view_warning(check_one_to_one(m, c.size))] if w)
    elif st.get("failed"):
        rows.append(["grid pixels where the model could not be inverted",
                     f'<span class="bad">{st["failed"]} of {st["points"]}</span>'])
        c.warnings.append(f"the model cannot be inverted at {st['failed']} of {st['points']} grid pixels of the "
                          "image (beyond a fold of the model?)")
    return out + _table(["distortion", "value"], rows)


def _section_uncertainty(c):
    from ..evaluation import image_grid, training_region
    from ..uncertainty import GRID, NOTE
    fu = c.diag.get("field_uncertainty")
    why = "this method gives no covariance of its distortion (hmldc does)"
    if isinstance(fu, dict) and fu.get("unavailable"):
        why = str(fu["unavailable"])
    std = None
    if isinstance(fu, dict) and _isnum(fu.get("rms_px")):
        q, (ny, nx) = _map_grid(c.size, 65)
        try:
            std = c.calib.field_std(q, gauge=image_grid(c.size, *GRID))
        except (InputError, ValueError, np.linalg.LinAlgError) as e:
            why = str(e)
    if std is None:
        return _note(f"No prediction of the field uncertainty: {_esc(why)}.")
    c.facts["field_std_rms"] = fu["rms_px"]
    c.facts["field_std_captured_rms"] = fu.get("captured_rms_px")
    try:
        hull = training_region(c.obs)
    except InputError:
        hull = None
    out = _note("Predicted standard deviation (px) of where each captured pixel lands in the undistorted image, "
                "up to a homography (any homography of an undistorted image is equally pinhole, so it is removed, "
                "as in the field error against a truth): the final fit's covariance of the distortion "
                "(noise from the residuals; outliers set aside) propagated through the "
                "model. Its RMS over the image predicts the RMS field error against the truth "
                "(checked by Monte Carlo on the simulation). <b>It " + _esc(NOTE) + "</b>: a model too simple "
                "for the lens, a board that is not flat or biased corners add error it does not show (a view's correlated "
                "corner errors it does count: the larger of an independent-noise and a per-view-clustered "
                "prediction). On real photographs two calibrations from disjoint halves of the views differed by up "
                "to 2&times; what it predicts inside the boards' hull (<code>benchmarks/bench_field_uncertainty.py "
                "--real</code>): read it as a lower bound.")
    out += _fig_html(_fig_field_std(c.size, q, std, (ny, nx), hull), "field uncertainty",
                     "Predicted std of the undistorted position, px (noise only); green: the training boards' hull.")
    rows = [["RMS over the whole image (33x25 grid)", _f(fu.get("rms_px"), ".3g", "px")],
            ["largest over the whole image", _f(fu.get("max_px"), ".3g", "px")],
            ["RMS inside the training boards' hull", _f(fu.get("board_rms_px"), ".3g", "px")],
            ["largest inside the training boards' hull", _f(fu.get("board_max_px"), ".3g", "px")],
            ["where the ray lands in the captured image: RMS over the whole image",
             _f(fu.get("captured_rms_px"), ".3g", "px")],
            ["where the ray lands in the captured image: largest over the whole image",
             _f(fu.get("captured_max_px"), ".3g", "px")]]
    return out + _table(["field uncertainty (noise only)", "value"], rows)


def _section_views(c):
    d = c.diag
    fit = d.get("distortion_fit") if isinstance(d.get("distortion_fit"), dict) else {}
    fit_view = fit.get("view_rms_px") or d.get("view_rms_px") or {}
    if not isinstance(fit_view, dict):
        fit_view = {}
    rows = []
    for label, o, mm, res in c.sets():
        for v in o.views:
            r = res[v.name][1]
            ok = np.all(np.isfinite(r), 1)
            dd = np.hypot(r[ok, 0], r[ok, 1])
            rows.append({"split": label, "name": v.name, "count": v.count, "total": o.board.size,
                         "mean": float(dd.mean()) if dd.size else None, "rms": _rms(r[ok]),
                         "max": float(dd.max()) if dd.size else None,
                         "fit_rms": fit_view.get(v.name) if label == "train" else None,
                         "straight": _get(mm, "straightness", "views", v.name),
                         "cr": _get(mm, "cross_ratio", "views", v.name),
                         "nce": _get(mm, "nce", "views", v.name, "mean")})
    vals = [r["rms"] for r in rows if _isnum(r["rms"])]
    med = float(np.median(vals)) if vals else None
    flagged = {r["name"] for r in rows if med and _isnum(r["rms"]) and r["rms"] > 2.5 * med and r["rms"] > 0.05}
    cells = [[f'<span class="bad">{_esc(r["name"])}</span>' if r["name"] in flagged else _esc(r["name"]),
              r["split"], f'{r["count"]}/{r["total"]}', _f(r["fit_rms"]), _f(r["mean"]), _f(r["rms"]),
              _f(r["max"]), _f(r["straight"]), _f(r["cr"], ".3g"), _f(r["nce"], ".3g")] for r in rows]
    if flagged:
        names = sorted(flagged)
        c.warnings.append(f"{len(names)} view(s) with a reprojection RMS above 2.5x the median "
                          f"({', '.join(names[:5])}{', ...' if len(names) > 5 else ''}): check their detections")
    out = _fig_html(_fig_view_bars(rows), "per-view reprojection RMS",
                    "Reprojection RMS per view (the residuals above); diamonds: the fit's own per-view RMS from "
                    "the diagnostics (training views).")
    out += '<div class="scroll">' + _table(
        ["view", "set", "corners", "fit RMS px", "e_d mean px", "RMS px", "max px", "straightness RMS px",
         "cross-ratio RMS", "NCE"], cells, left=(0, 1)) + "</div>"
    out += _note("fit RMS: the method's own residual at the end of its fit (training views); e_d: distance "
                 "observed &harr; re-projected corner (paper eq. 17); straightness: distance of the undistorted "
                 "corners to their row/column lines (ideal px); cross-ratio: deviation of the undistorted "
                 "cross-ratios from the board's (dimensionless); NCE: Weng's normalised calibration error "
                 "(eq. 18; 1 = as large as the digitisation noise). Red: RMS above 2.5x the median.")
    return out


def _section_metrics(c):
    sets = [(label, o, mm) for label, o, mm, _ in c.sets()]

    def row(name, unit, *keys, fmt=".4g"):
        return [name, unit] + [_f(_get(mm, *keys), fmt) for _, _, mm in sets]

    rows = [row("e_d mean (eq. 17)", "px", "e_d", "mean_px"), row("e_d RMS", "px", "e_d", "rms_px"),
            row("e_d max", "px", "e_d", "max_px"),
            row("NCE mean (eq. 18, poses by PnP)", "&ndash;", "nce", "mean", fmt=".3g")]
    if c.truth is not None:
        rows += [row("NCE mean vs truth (aligned)", "&ndash;", "nce_truth", "mean", fmt=".3g"),
                 row("NCE mean vs truth (as printed in the paper)", "&ndash;", "nce_paper", "mean", fmt=".3g")]
    rows += [row("straightness RMS", "ideal px", "straightness", "rms_px"),
             row("straightness max", "ideal px", "straightness", "max_px"),
             row("cross-ratio RMS", "&ndash;", "cross_ratio", "rms", fmt=".3g"),
             row("cross-ratio max", "&ndash;", "cross_ratio", "max", fmt=".3g"),
             ["corners", ""] + [str(_get(mm, "n_points") or "&mdash;") for _, _, mm in sets],
             ["corners that could not be re-projected", ""] + [str(_get(mm, "e_d", "failed") or 0)
                                                               for _, _, mm in sets]]
    out = _table(["metric", "unit"] + [f"{label} ({len(o)} views)" for label, o, _ in sets], rows, left=(0, 1))
    for label, notes in (("train", c.notes_train), ("test", c.notes_test)):
        for n in notes:
            out += _note(f"{label}: {n}")
    if c.test is None:
        out += _note("No test observations were given: every number here is measured on the data the model was "
                     "fitted to.")
    out += _held_out_block(c)
    if c.truth is not None:
        out += _truth_block(c)
    return out


def _held_out_block(c):
    """The held-out error the CLI printed (model.json's diagnostics.held_out), or how to get one."""
    from ..evaluation.crossval import held_out_line
    h = c.diag.get("held_out")
    out = "<h3>Held-out error (cross-validation)</h3>"
    if not isinstance(h, dict) or not _isnum(h.get("mean_error_px")):
        why = h.get("skipped") if isinstance(h, dict) else None
        return out + _note((f"No held-out error: {_esc(why)}. " if why else "The model carries no held-out error. ")
                           + "<code>lenscal calibrate IMAGES --output-dir DIR</code> measures it by 5-fold "
                           "cross-validation over the views (<code>--kfold K</code>) and stores it in model.json "
                           "(<code>diagnostics.held_out</code>); <code>lenscal report --test FILE</code> evaluates "
                           "the model on views of your own that it was not fitted to.")
    c.facts["held_out"] = h
    rows = [[str(f.get("fold")), _esc(", ".join(f.get("test_views", [])[:8])
                                      + (", ..." if len(f.get("test_views", [])) > 8 else "")),
             _f(f.get("mean_error_px"), ".4f"), _f(f.get("nce"), ".3f"), _f(f.get("train_error_px"), ".4f")]
            for f in h.get("folds", [])]
    rows.append(["<b>mean</b>", "", f"<b>{_f(h['mean_error_px'], '.4f')}</b>", _f(h.get("nce"), ".3f"),
                 _f(h.get("train_error_px"), ".4f")])
    out += _note("<b>" + _esc(held_out_line(h)) + "</b> (as <code>lenscal calibrate</code> printed it). "
                 + _esc(h.get("about", "")) + ".")
    return out + _table(["fold", "held-out views", "held-out error px", "NCE", "training error px"], rows, left=(0, 1))


def _truth_block(c):
    fe = _get(c.m_train, "field") or {}
    im, tr = fe.get("image") or {}, fe.get("train_region") or {}
    c.facts["field_rms"] = im.get("rms_px")
    out = "<h3>Against the truth</h3>" + _table(["residual distortion field vs truth", "RMS px", "max px", "pixels"], [
        ["whole image", _f(im.get("rms_px")), _f(im.get("max_px")), str(im.get("points", "&mdash;"))],
        [f"training region ({100 * (tr.get('area_fraction') or 0):.0f}% of the image)", _f(tr.get("rms_px")),
         _f(tr.get("max_px")), str(tr.get("points", "&mdash;"))]])
    out += _note("Residual field: both models undistort a grid of captured pixels, the best homography between the "
                 "two ideal images is removed (it is unobservable), and what is left is the error.")
    fig, err = _safe(_fig_truth_field, c.calib, c.truth, c.size)
    if fig is not None:
        out += _fig_html(fig, "residual field vs truth", "Residual distortion against the truth, px.")
    else:
        out += _note(f"no residual-field figure: {_esc(err)}")
    pe = _get(c.m_train, "parameters") or {}
    rows = [[_esc(k), _f(v.get("estimated"), ".6g"), _f(v.get("true"), ".6g"), _f(v.get("error"), ".3g")]
            for k, v in (pe.get("params") or {}).items()]
    ce = pe.get("centre_error_px")
    if ce:
        rows.append(["centre (u0, v0), px", "", "", f"({ce[0]:+.3g}, {ce[1]:+.3g})"])
    for k, v in (pe.get("camera_matrix") or {}).items():
        rows.append([f"{_esc(k)}, px", "", "", _f(v, "+.4g")])
    if rows:
        out += _table(["parameter", "estimated", "true", "error"], rows)
    if pe.get("note"):
        out += _note(_esc(pe["note"]))
    return out


def _section_parameters(c):
    m, unc, size = c.model, c.unc, c.size
    eff = _corner_effects(m, size)
    std = unc["std"]
    total = 0.0 if isinstance(m, SplineModel) else sum(abs(v) * eff[k] for k, v in m.params().items()
                                                       if _isnum(eff.get(k)))
    biggest = c.facts.get("max_distortion")
    if _isnum(biggest) and total > 10 * max(biggest, 1.0):
        c.warnings.append(f"the distortion coefficients largely cancel each other (their separate effects at the "
                          f"image corner add up to {total:.3g} px for a distortion of at most {biggest:.3g} px): "
                          "individually they mean little")
    scale = f"{m.scale[0]:.6g}" + (f" x {m.scale[1]:.6g}" if m.scale[0] != m.scale[1] else "")
    rows = []
    if isinstance(m, SplineModel):  # the base's (fixed) coefficients, then the field in one line
        rows += [[f"<b>{_esc(k)}</b>", _f(v, ".6g"), "", f"{_esc(m.base_model.name)} base (held fixed)", "", ""]
                 for k, v in m.base_model.params().items()]
        w, h = size
        U, V = np.meshgrid(np.linspace(0, w - 1, 33), np.linspace(0, h - 1, 25))
        (fx, fy), _, _ = m.field_xy(U.ravel(), V.ravel(), 0)
        mag = np.hypot(fx, fy)
        nx, ny = m.config["cells"]
        rows.append(["<b>field</b>", f"{len(m.param_names)} coefficients", "",
                     f"cubic B-spline residual field, {nx} x {ny} cells over the image", _f(float(mag.max()), ".3g"),
                     f"RMS {float(np.sqrt(np.mean(mag ** 2))):.3g}"])
    for name, val in ([] if isinstance(m, SplineModel) else m.params().items()):
        s, e = std.get(name), eff.get(name)
        rows.append([f"<b>{_esc(name)}</b>", _f(val, ".6g"), _f(s, ".2g"), _meaning(m, name),
                     _f(abs(val) * e if _isnum(e) else None, ".3g"), _f(s * e if _isnum(s) and _isnum(e) else None,
                                                                        ".2g")])
    for i, name in enumerate(("u0", "v0")):
        rows.append([f"<b>{name}</b>", _f(m.centre[i], ".6g"), _f(std.get(name), ".2g"),
                     "distortion centre, px" + (" (= principal point of K)" if isinstance(m, OpenCVModel) else ""),
                     "", ""])
    if isinstance(m, PolynomialModel):
        form = ("q<sub>ideal</sub> = q &minus; S&middot;&delta;(x), x = (q &minus; c)/S: closed form distorted "
                "&rarr; ideal (paper eqs. 2, 13)")
    elif isinstance(m, OpenCVModel):
        form = ("OpenCV's Brown&ndash;Conrady model, closed form ideal &rarr; distorted, normalised by the focal "
                "lengths about the principal point")
    else:
        form = ""
    out = _note(f"<b>{_esc(m.name)}</b> model {_esc(m.config)}: {form}. Coefficients are dimensionless (offsets "
                f"from the centre c divided by S = {scale} px); the centre is in px.")
    out += _table(["parameter", "value", "std (1&sigma;)", "meaning", "effect at the farthest image corner, px",
                   "1&sigma; at the corner, px"], rows, left=(0, 3))
    out += _note("Effect at the corner: |&part;q/&part;&theta;|&middot;|&theta;| at the image corner where it is "
                 "largest, i.e. how many pixels the term moves that corner (and the same for one standard "
                 "deviation).")
    if _has_K(c.calib):
        K = np.asarray(c.calib.camera_matrix)
        krows = [[n, _f(v, ".6g"), _f(std.get(n), ".2g"), "px"] for n, v in
                 (("fx", K[0, 0]), ("fy", K[1, 1]), ("cx", K[0, 2]), ("cy", K[1, 2]), ("skew", K[0, 1]))]
        out += "<h3>Pinhole camera matrix K (of the ideal image)</h3>" + _table(
            ["parameter", "value", "std (1&sigma;)", "unit"], krows)
    else:
        out += _note("The model has no camera matrix K.")
    out += "<h3>Uncertainty</h3>"
    if not unc["source"]:
        out += _note("The model's diagnostics hold no uncertainty for this method.")
        return out + "".join(_note(n) for n in unc["notes"])
    rows = [["source", _esc(unc["source"])]]
    if unc["cond"] is not None:
        rows.append(["condition number (normal matrix scaled to unit diagonal)", _f(unc["cond"], ".3g")])
        c.facts["condition"] = unc["cond"]
    if unc["sigma_px"] is not None:
        rows.append(["corner noise estimated from the fit residuals", _f(unc["sigma_px"], ".3g", "px")])
    out += _table(None, rows, left=(0, 1), cls="kv") + "".join(_note(n) for n in unc["notes"])
    if unc["corr"] is not None:
        names, C = unc["names"], unc["corr"]
        out += _fig_html(_fig_corr(names, C), "parameter correlation", "Correlation of the fitted distortion "
                                                                       "parameters.")
        pairs = sorted(((abs(C[i, j]), names[i], names[j], C[i, j]) for i in range(len(names))
                        for j in range(i + 1, len(names)) if abs(C[i, j]) > 0.9), reverse=True)
        if pairs:
            out += _note("Strongly correlated (|r| &gt; 0.9): " + ", ".join(
                f"{_esc(a)}&ndash;{_esc(b)} ({r:+.3f})" for _, a, b, r in pairs[:6])
                + ". The data barely tell these apart: each is less certain on its own than the distortion field "
                  "they make together.")
    if unc["cond"] is not None and unc["cond"] > 1e8:
        c.warnings.append(f"the distortion fit is badly conditioned (condition number {unc['cond']:.2g})")
    return out


def _section_summary(c):
    m_train, m_test = c.m_train, c.m_test
    tiles = [_tile(_f(_get(m_train, "e_d", "rms_px") or _rms(_stack(c.res_train)[1]), ".3g", "px"),
                   "train reprojection RMS")]
    last = m_train
    if c.test is not None:
        tiles.append(_tile(_f(_get(m_test, "e_d", "rms_px") or _rms(_stack(c.res_test)[1]), ".3g", "px"),
                           "test reprojection RMS"))
        last = m_test
    from ..evaluation.crossval import held_out_line
    h = c.facts.get("held_out")
    if h:
        tiles.append(_tile(_f(h["mean_error_px"], ".4f", "px"), f"held-out error ({h.get('kfold', '?')}-fold CV)"))
    label = "test" if c.test is not None else "train"
    tiles.append(_tile(_f(_get(last, "nce", "mean"), ".3g"), f"{label} NCE"))
    tiles.append(_tile(_f(_get(last, "straightness", "rms_px"), ".3g", "px"), f"{label} straightness RMS"))
    if c.truth is not None:
        tiles.append(_tile(_f(c.facts.get("field_rms"), ".3g", "px"), "field error vs truth (RMS)"))
    tiles.append(_tile(_f(c.facts.get("max_distortion"), ".3g", "px"), "largest distortion"))
    if c.facts.get("field_std_rms") is not None:
        tiles.append(_tile(_f(c.facts["field_std_rms"], ".3g", "px"), "field uncertainty (RMS, noise only)"))
    if c.facts.get("field_std_captured_rms") is not None:
        tiles.append(_tile(_f(c.facts["field_std_captured_rms"], ".3g", "px"),
                           "where rays land in the image: uncertainty (RMS, noise only)"))
    spread = (c.calib.diagnostics.get("model_selection") or {}).get("spread") or {}
    if spread.get("rms_px") is not None:
        tiles.append(_tile(_f(spread["rms_px"], ".3g", "px"), "model spread over the image (RMS)"))
    tiles.append(_tile(f"{100 * c.facts.get('hull_fraction', 0):.0f}%", "image inside the training hull"))
    if c.facts.get("export_max") is not None:
        tiles.append(_tile(_f(c.facts["export_max"], ".3g", "px"), "OpenCV export max error"))
    if c.facts.get("condition") is not None:
        tiles.append(_tile(_f(c.facts["condition"], ".2g"), "condition number"))
    w, h = c.size
    b = c.obs.board
    info = [["method", _esc(c.calib.method or "unknown")],
            ["options", _esc(", ".join(f"{k}={v}" for k, v in (c.calib.options or {}).items()) or "-")],
            ["image", f"{w} x {h} px"],
            ["board", f"{b.rows} x {b.cols} corners, spacing {b.spacing:g} {_esc(b.unit)}"],
            ["training views", f"{len(c.obs)} ({sum(v.count for v in c.obs.views)} corners)"],
            ["test views", f"{len(c.test)} ({sum(v.count for v in c.test.views)} corners)" if c.test is not None
             else "none"],
            ["held-out error", _esc(held_out_line(h)) if h else '<a href="#metrics">none in the model</a>'],
            ["truth", "given" if c.truth is not None else "none"],
            ["distortion model", _esc(repr(c.model))]]
    fit = c.diag.get("distortion_fit") if isinstance(c.diag.get("distortion_fit"), dict) else {}
    if fit:
        rms = fit.get("rms_px")
        info.append(["distortion fit", _esc(f"{'converged' if fit.get('success') else 'NOT converged'} "
                                            f"({fit.get('message', '')}), {fit.get('iterations', '?')} iterations, "
                                            f"RMS {rms:.4g} px" if _isnum(rms) else "")])
        if fit.get("success") is False:
            c.warnings.append("the distortion fit did not converge")
    if _isnum(c.diag.get("seconds")):
        info.append(["calibration time", f"{c.diag['seconds']:.2f} s"])
    out = '<div class="tiles">' + "".join(tiles) + "</div>"
    out += "".join(_note("&#9888; " + _esc(wm), "warn") for wm in dict.fromkeys(c.warnings))
    return out + _table(None, info, left=(0, 1), cls="kv")


def make_report(calib: Calibration, obs: Observations, *, test: Observations | None = None, truth=None,
                images=None, title: str | None = None, sources: dict | None = None, conversions=None) -> str:
    """The HTML report of ``calib`` with its training observations ``obs``, as one string.

    ``test``: held-out observations (same board and image size); ``truth``: the ground truth of a
    simulation (anything :func:`lenscal.evaluation.as_truth` takes) for the field and parameter
    errors; ``images``: a folder (or a list of image files) of which up to two are shown
    undistorted, views named like the files first; ``title``; ``sources``: {label: file name} listed
    under the title. ``conversions``: the OpenCV conversions of the exports written beside the report
    ({coefficients: OpenCVConversion}, from :func:`lenscal.export.best_conversion`), so that the page
    quotes the same files (computed here when not given). Observations or truth of another board
    or image size -> InputError.
    """
    if importlib.util.find_spec("matplotlib") is None:
        raise LenscalError("the report needs matplotlib: pip install 'lenscal[plots]'")
    t = _check_inputs(calib, obs, test, truth)
    paths, img_notes = _image_paths(images, obs.names + (test.names if test is not None else []))
    from ..methods.outliers import outlier_mask, without
    set_aside = outlier_mask(obs, calib.diagnostics.get("outliers"))
    obs_all = obs
    if set_aside.any():  # the corners the fit set aside: listed and marked, not in the metrics
        obs = without(obs, set_aside)
    with stage("report", total=len(SECTIONS) + 1, unit="section") as bar:
        bar.set_postfix_str("metrics and residuals", refresh=False)
        c = _Ctx(calib, obs, test, t)
        c.outliers = [(v.name, int(k), v.corners[k]) for v, row in zip(obs_all.views, set_aside)
                      for k in np.flatnonzero(row)]
        if calib.poses:
            unknown = [n for n in obs.names if n not in calib.poses]
            if unknown:
                c.warnings.append(f"{len(unknown)} of {len(obs)} views of the observations are not among the "
                                  f"model's training views (e.g. {unknown[0]!r}): are these the observations it "
                                  "was calibrated on?")
        bar.update(1)
        sec = _sections(c, bar, conversions, images, paths, img_notes, test)
    return _page(c, sec, title, sources)


def _sections(c, bar, conversions, images, paths, img_notes, test):
    """The sections' HTML by id, each a step of the ``bar``; the summary last (it shows what the
    others found)."""
    calib, obs = c.calib, c.obs
    builders = {"coverage": _section_coverage, "residuals": _section_residuals, "distortion": _section_distortion,
                "uncertainty": _section_uncertainty, "views": _section_views, "metrics": _section_metrics, "parameters": _section_parameters,
                "exports": lambda c: _section_exports(c, conversions), "model": _section_model}
    if images is not None:
        builders["images"] = lambda c: _images_section(calib, paths, img_notes, (("train", obs), ("test", test)))
    builders["summary"] = _section_summary  # last: it shows what the others found
    bar.total = len(builders) + 1
    sec = {}
    for key, build in builders.items():
        bar.set_postfix_str(key, refresh=False)
        sec[key] = build(c)
        bar.update(1)
    return sec


def _page(c, sec, title, sources):
    """The whole document around the sections."""
    from lenscal import __version__
    title = title or "lenscal calibration report"
    present = [(k, v) for k, v in SECTIONS if k in sec]
    nav = "<nav>" + "".join(f'<a href="#{k}">{_esc(v)}</a>' for k, v in present) + "</nav>"
    src = ""
    if sources:
        src = '<p class="meta">' + " &middot; ".join(f"{_esc(k)}: <code>{_esc(v)}</code>"
                                                      for k, v in sources.items() if v) + "</p>"
    body = "".join(f'<section id="{k}"><h2>{_esc(v)}</h2>{sec[k]}</section>' for k, v in present)
    foot = (f'<p class="meta">Made by lenscal {_esc(__version__)}. Pixels: (0, 0) is the centre of the top-left '
            "pixel, u right, v down.</p>")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"><title>{_esc(title)}</title>"
            f"<style>{_CSS}</style></head><body><main><h1>{_esc(title)}</h1>{src}{nav}{body}{foot}</main>"
            "</body></html>\n")


def _section_model(c):
    sel = c.calib.diagnostics.get("model_selection")
    m = c.model
    if not sel:
        return _note(f"The {_esc(m.name)} model was given ({_esc(', '.join(m.param_names) or 'no coefficients')}); "
                     "no model was chosen from the data.")
    rows = []
    cands = [r for r in sel["candidates"] if r.get("heldout_rms_px") is not None or r.get("train_rms_px") is not None]
    cands.sort(key=lambda r: (r.get("heldout_rms_px") if r.get("heldout_rms_px") is not None
                              else r.get("train_rms_px")))
    for r in cands[:_MAX_SMALL_MULTIPLES]:
        state = "chosen" if r.get("chosen") else ("not one-to-one" if r.get("one_to_one") is False else "")
        name = f"<b>{_esc(r['model'])}</b>" if r.get("chosen") else _esc(r["model"])
        rows.append([name, str(r["coefficients"]), _f(r.get("heldout_rms_px"), ".5f"), _f(r.get("train_rms_px"), ".5f"),
                     _f(r.get("extrapolation_rms_px"), ".5f"), "fitted" if r.get("fitted") else "second order",
                     _esc(state)])
    out = _note(f"Chosen: <b>{_esc(sel['chosen'])}</b>, by {_esc(sel['criterion'])}. Only models whose "
                "undistortion is one-to-one over the whole image may be chosen.")
    out += _table(["model", "coefficients", "held-out RMS px", "training RMS px", "outer corners RMS px", "scored", ""],
                  rows, left=(0, 5, 6))
    for n in sel.get("notes", []):
        out += _note(_esc(n))
    spread = sel.get("spread")
    if isinstance(spread, dict) and not spread.get("members"):
        out += _note(_esc(spread_line(spread)))
    elif isinstance(spread, dict):
        out += _note(f"Models the data cannot tell from {_esc(spread.get('about') or 'the chosen one')} (neither "
                     "predicts held-out views better by the margin) and how far apart it and they put the same ray in "
                     "the image (px of the captured image, "
                     "up to a homography of the undistorted image): where they part, the data do not decide the "
                     "distortion (the model-choice part of its uncertainty; the field uncertainty below is the "
                     "noise part).")
        out += _table(["tied model", "RMS over the image px", "largest px", "RMS inside the boards' hull px",
                       "largest inside px"],
                      [[_esc(r["model"]), _f(r.get("rms_px"), ".3g"), _f(r.get("max_px"), ".3g"),
                        _f(r.get("board_rms_px"), ".3g"), _f(r.get("board_max_px"), ".3g")]
                       for r in spread["members"]], left=(0,))
        out += _spread_map_html(c.model, c.size, c.obs, spread)
    return out



def _section_exports(c, conversions=None):
    from ..export import (EXPORT_CANDIDATES, FAITHFUL_MAX_PX, FAITHFUL_RMS_PX, ROS_MODELS, best_conversion,
                          export_warning)
    calib, size = c.calib, c.size
    if not _has_K(calib):
        return _note("The model has no camera matrix K: it can only be exported as lenscal JSON "
                     "(OpenCV and ROS need K).")
    table = dict(conversions or {})
    try:
        conv, table = best_conversion(calib, "opencv", conversions=table)
        ros, _ = best_conversion(calib, "ros", conversions=table)
    except (EstimationError, InputError) as e:
        return _note(f"No OpenCV model could be fitted: {_esc(e)}", "warn")
    rows = []
    for n, cv in table.items():
        carriers = ["OpenCV YAML"] + ([f"ROS {ROS_MODELS[n]}"] if n in ROS_MODELS else [])
        written = [f for f, ok in (("OpenCV", cv is conv), ("ROS", cv is ros)) if ok]
        where = ", ".join(carriers) + (f" &mdash; <b>written ({', '.join(written)})</b>" if written else "")
        if isinstance(cv, str):
            rows.append([_esc(str(n)), where, "&mdash;", "&mdash;", "&mdash;", "&mdash;", "&mdash;", _esc(cv)])
            continue
        def mark(text):
            return text if cv.faithful else f'<span class="bad">{text}</span>'
        share = "&mdash;" if cv.faithful_fraction is None else f"{100 * cv.faithful_fraction:.3g}&nbsp;%"
        rows.append([_esc(cv.label) + (f" ({' '.join(cv.model.param_names)})"), where,
                     mark(_f(cv.board_rms_px, ".3g")), mark(_f(cv.board_max_px, ".3g")),
                     mark(_f(cv.rms_px, ".3g")) if cv.board_rms_px is None else _f(cv.rms_px, ".3g"),
                     mark(_f(cv.max_px, ".3g")) if cv.board_rms_px is None else _f(cv.max_px, ".3g"), share,
                     _esc(", ".join(f"{k}={v:.5g}" for k, v in cv.model.params().items()))])
    out = _table(["OpenCV model", "format", "boards RMS px", "boards max px", "image RMS px", "image max px",
                  f"within {FAITHFUL_MAX_PX:g} px (share of the pixels with a ray)", "coefficients"], rows,
                 left=(0, 1, 7))
    out += _note("Error of each OpenCV model against this calibration at <i>every</i> pixel, "
                 "|D<sub>cv</sub>(U(q)) &minus; q| in the captured image, inside the training boards' hull and over "
                 "the whole image; K is kept. Each format gets the model that reproduces the calibration best "
                 f"inside the boards ({', '.join(map(str, EXPORT_CANDIDATES['opencv']))} for OpenCV, "
                 f"{', '.join(map(str, EXPORT_CANDIDATES['ros']))} for ROS). The lenscal JSON model is exact. "
                 f"Red: not faithful inside the boards (over the image without poses): above {FAITHFUL_RMS_PX:g} px "
                 f"RMS or {FAITHFUL_MAX_PX:g} px max. \"Within {FAITHFUL_MAX_PX:g} px\": the share of the pixels where "
                 f"this calibration has a ray at which the OpenCV model is within {FAITHFUL_MAX_PX:g} px and OpenCV's "
                 f"undistortion converges.")
    best = conv.region_errors[1]
    c.facts["export_max"] = best
    warning = export_warning(calib, conv)
    if warning:
        c.warnings.append(f"OpenCV export: {warning}")
    if not conv.exact:
        q, (ny, nx) = _map_grid(size, 81)
        e = np.hypot(*(conv.model.forward(calib.undistort(q)) - q).T)
        out += _fig_html(_fig_map(size, q, np.minimum(e, 10 * max(best, 1e-3)), f"{conv.label} export: error", "px",
                                  (ny, nx), "magma_r"), "conversion error map",
                         f"Where the written {conv.label} OpenCV export differs from the model (captured-image px; "
                         f"clipped at {10 * max(best, 1e-3):.2g} px).")
    return out


def write_report(calib: Calibration, obs: Observations, path, **options) -> Path:
    """Write :func:`make_report` (``options`` as there) to ``path``, atomically; returns the path."""
    page = make_report(calib, obs, **options)
    write_atomic(path, page)
    return Path(path)
