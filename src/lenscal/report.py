"""One self-contained HTML page that shows a calibration: what data it saw, how well it fits, what
distortion it found, how sure it is, and what its exports lose.

:func:`make_report` returns the page as a string; :func:`write_report` writes it atomically;
``lenscal report`` (:func:`register_cli`) does the same from files. The page needs nothing but a
browser: every figure is a PNG embedded as a ``data:`` URI, the style sheet is inline, there is
no script and no external resource. This is the only module that imports matplotlib, and only
when a report is made (``matplotlib.figure.Figure`` on the Agg canvas; pyplot and the global
backend are never touched).

Sections (ids, in order; ``images`` only when images are given): ``summary``, ``coverage``,
``residuals``, ``distortion``, ``views``, ``metrics``, ``parameters``, ``exports``, ``images``.

Where the numbers come from:

- residuals (distorted px) = observed corner - ``D(K [R|t] p)``, the pose of each view estimated
  from the view itself by :func:`lenscal.evaluation.metrics.test_error` (PnP on the undistorted corners,
  then refined on the distorted reprojection error), so they are the residuals behind e_d. A model
  without K is re-projected through a per-view homography fitted to its undistorted corners.
- metrics: :func:`lenscal.evaluation.metrics.evaluate` on the training and (if given) test observations;
  with a truth also the residual field against the true distortion.
- distortion field: ``U(q) - q`` (ideal minus distorted pixel) over the whole image.
- uncertainty: ``diagnostics["distortion_fit"]["uncertainty"]`` (hmldc) re-expressed on the
  model's own normalisation scale, or ``diagnostics["std"]`` (fccm).
- exports: :func:`lenscal.export.convert_to_opencv` with 5 (OpenCV / ROS plumb_bob) and 8
  (rational) coefficients.
"""
from __future__ import annotations

import base64
import html
import io
import math
import sys
from pathlib import Path

import numpy as np

from ._io import jsonable, write_atomic
from .images import IMAGE_EXTENSIONS
from .calibration import Calibration
from .models import OpenCVModel, PolynomialModel
from .errors import EstimationError, InputError, LenscalError
from .observations import Observations

__all__ = ["make_report", "write_report", "register_cli", "SECTIONS"]

SECTIONS = (("summary", "Summary"), ("coverage", "Coverage of the image"), ("residuals", "Residuals"),
            ("distortion", "Distortion field"), ("views", "Per-view errors"),
            ("metrics", "Train / test metrics"), ("parameters", "Parameters and uncertainty"),
            ("exports", "Exports"), ("images", "Undistorted images"))

_DPI = 80
_MAX_SMALL_MULTIPLES = 48
_MAX_IMAGES = 2
_WARN_CONVERSION_PX = 0.1
_TRAIN_COLOUR, _TEST_COLOUR = "#1f77b4", "#ff7f0e"


# ============================================================================ small helpers
def _esc(x) -> str:
    return html.escape(str(x), quote=True)


def _isnum(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and math.isfinite(x)


def _f(x, fmt=".4g", unit="") -> str:
    """A number for a table cell; an em dash when missing or not finite."""
    if not _isnum(x):
        return "&mdash;"
    s = format(float(x), fmt)
    return f"{s}&nbsp;{unit}" if unit else s


def _ordinal(n: int) -> str:
    return f"{n}{'th' if 10 <= n % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(n % 10, 'th')}"


def _nice_down(x) -> float:
    """The largest of 1, 2, 5 x 10^k not above ``x`` (> 0)."""
    if not (x > 0 and math.isfinite(x)):
        return 1.0
    e = math.floor(math.log10(x))
    for m in (5, 2, 1):
        if m * 10 ** e <= x * (1 + 1e-12):
            return float(m * 10 ** e)
    return float(10 ** e)


def _figure(w_in, h_in):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(w_in, h_in), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png_bytes(fig) -> bytes:
    """The figure as PNG, reduced to a 256-colour palette when Pillow is there (a third of the size;
    plots have few colours)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI, metadata={"Software": None})
    raw = buf.getvalue()
    try:
        from PIL import Image
        none = getattr(getattr(Image, "Dither", Image), "NONE")
        im = Image.open(io.BytesIO(raw)).convert("RGB").quantize(colors=256, dither=none)
        out = io.BytesIO()
        im.save(out, format="PNG", optimize=True)
    except (ImportError, AttributeError, OSError, ValueError):
        return raw
    small = out.getvalue()
    return small if len(small) < len(raw) else raw


def _img_tag(png: bytes, alt: str) -> str:
    w = int.from_bytes(png[16:20], "big")
    h = int.from_bytes(png[20:24], "big")
    b64 = base64.b64encode(png).decode("ascii")
    return f'<img src="data:image/png;base64,{b64}" width="{w}" height="{h}" alt="{_esc(alt)}">'


def _fig_html(fig, alt: str, caption: str = "") -> str:
    tag = _img_tag(_png_bytes(fig), alt)
    cap = f"<figcaption>{caption}</figcaption>" if caption else ""
    return f"<figure>{tag}{cap}</figure>"


def _image_axes(ax, size, *, labels=True):
    """Axes in image pixel coordinates: x right, y down, the image's border drawn."""
    from matplotlib.patches import Rectangle
    w, h = size
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.add_patch(Rectangle((-0.5, -0.5), w, h, fill=False, lw=0.8, ec="0.3"))
    if labels:
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
    else:
        ax.set_xticks([])
        ax.set_yticks([])


def _table(header, rows, *, left=(0,), cls="") -> str:
    """HTML table; cells are pre-formatted HTML (escape text before). Columns ``left`` are
    left-aligned (text), the others right-aligned (numbers). ``header`` None = no header row."""
    def cell(tag, i, c):
        return f'<{tag} class="l">{c}</{tag}>' if i in left else f"<{tag}>{c}</{tag}>"
    head = "" if header is None else \
        "<thead><tr>" + "".join(cell("th", i, h) for i, h in enumerate(header)) + "</tr></thead>"
    body = "".join("<tr>" + "".join(cell("td", i, c) for i, c in enumerate(r)) + "</tr>" for r in rows)
    c = f' class="{cls}"' if cls else ""
    return f"<table{c}>{head}<tbody>{body}</tbody></table>"


def _note(text, kind="note") -> str:
    return f'<p class="{kind}">{text}</p>'


def _safe(fn, *args, **kw):
    """(value, None) or (None, message) when the metric cannot be computed for this data."""
    try:
        return fn(*args, **kw), None
    except InputError:
        raise
    except (EstimationError, LenscalError, ImportError, np.linalg.LinAlgError) as e:
        return None, f"{type(e).__name__}: {e}"


# ============================================================================ analysis
def _check_inputs(calib, obs, test, truth):
    from .evaluation import as_truth, check_compatible
    if not isinstance(calib, Calibration):
        raise InputError(f"`calib` must be a lenscal.Calibration, got {type(calib).__name__}")
    check_compatible(calib, obs, "obs")
    if len(obs) == 0:
        raise InputError("`obs` has no views: the report needs the training observations")
    if test is not None:
        check_compatible(calib, test, "test")
        if test.board != obs.board:
            raise InputError(f"`test` board {test.board!r} differs from the board of `obs` {obs.board!r}")
        if len(test) == 0:
            raise InputError("`test` has no views")
    t = None
    if truth is not None:
        t = as_truth(truth)
        if tuple(t["image_size"]) != tuple(calib.image_size):
            raise InputError(f"the truth is for {t['image_size'][0]}x{t['image_size'][1]} px images but the model "
                             f"is for {calib.image_size[0]}x{calib.image_size[1]} px images")
        if t["board"] != obs.board:
            raise InputError(f"the truth's board {t['board']!r} differs from the board of `obs` {obs.board!r}")
        for name, o in (("obs", obs), ("test", test)):
            if o is None:
                continue
            missing = [n for n in o.names if n not in t["poses"]]
            if missing:
                raise InputError(f"view {missing[0]!r} of `{name}` is not in the truth "
                                 f"({len(missing)} of {len(o)} views missing)")
    return t


def _has_K(calib) -> bool:
    K = calib.camera_matrix
    return K is not None and np.shape(K) == (3, 3) and np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0


def _metrics(calib, obs, truth, train):
    """evaluate() when the model has K; else the pinhole-free metrics only. Errors as notes."""
    from . import evaluation as ev
    notes = []
    if _has_K(calib):
        m, err = _safe(ev.evaluate, calib, obs, truth=truth, train=train)
        if m is not None:
            return m, notes
        few = [v.name for v in obs.views if v.count < 6]
        if few and len(few) < len(obs):  # retry without the views that have too few corners for a pose
            m, _ = _safe(ev.evaluate, calib, obs.subset([v.name for v in obs.views if v.count >= 6]),
                         truth=truth, train=train)
            if m is not None:
                notes.append(f"{len(few)} view(s) with fewer than 6 corners are left out of the metrics "
                             f"({_esc(', '.join(few[:5]))}{', ...' if len(few) > 5 else ''}): {_esc(err)}")
                return m, notes
        notes.append(f"e_d and NCE could not be computed: {_esc(err)}")
    else:
        notes.append("the model has no camera matrix K: e_d and NCE (which need a pose) are not available; "
                     "residuals use a per-view homography")
    m = {"method": calib.method, "n_views": len(obs), "n_points": int(sum(v.count for v in obs.views)),
         "views": obs.names, "e_d": None, "nce": None}
    for key, fn in (("straightness", ev.straightness_error), ("cross_ratio", ev.cross_ratio_error)):
        m[key], err = _safe(fn, calib, obs)
        if err:
            notes.append(f"{key}: {_esc(err)}")
    if truth is not None:
        m["field"], err = _safe(ev.field_errors, calib, truth, train=train)
        if err:
            notes.append(f"field error: {_esc(err)}")
        m["parameters"], err = _safe(ev.parameter_errors, calib, truth["distortion"], truth_K=truth["K"])
    return jsonable(m), notes


def _residuals(calib, obs, metrics):
    """Per view: (observed corners (N, 2), residual observed - reprojected (N, 2), NaN = none), and
    how the pose was obtained."""
    from .estimation.pinhole import apply_homography, fit_homography, project
    p3 = obs.board.object_points()
    ed = (metrics or {}).get("e_d") or {}
    poses = ed.get("views") or {}
    out = {}
    source = "pose" if poses else "homography"
    for v in obs.views:
        q = np.asarray(v.corners, float)
        qr = None
        pv = poses.get(v.name)
        if pv and pv.get("rvec") is not None:
            qr = calib.distort(project(p3, calib.camera_matrix, np.asarray(pv["rvec"], float),
                                       np.asarray(pv["tvec"], float)))
        else:
            qi = calib.undistort(q)
            try:
                H = fit_homography(p3[:, :2], qi)
                qr = calib.distort(apply_homography(H, p3[:, :2]))
            except EstimationError:
                qr = None
        r = np.full_like(q, np.nan) if qr is None else q - qr
        out[v.name] = (q, r)
    return out, source


def _stack(res):
    if not res:
        return np.zeros((0, 2)), np.zeros((0, 2))
    q = np.concatenate([a for a, _ in res.values()])
    r = np.concatenate([b for _, b in res.values()])
    ok = np.all(np.isfinite(q), 1) & np.all(np.isfinite(r), 1)
    return q[ok], r[ok]


def _rms(r):
    r = np.asarray(r, float)
    r = r[np.all(np.isfinite(r), 1)] if r.ndim == 2 else r[np.isfinite(r)]
    if r.size == 0:
        return None
    d2 = np.sum(r * r, axis=1) if r.ndim == 2 else r * r
    return float(np.sqrt(d2.mean()))


def _uncertainty(calib):
    """Standard deviations by theta name (on the model's own scale), correlation, condition number."""
    d = calib.diagnostics or {}
    fit = d.get("distortion_fit") if isinstance(d.get("distortion_fit"), dict) else {}
    refined = isinstance(d.get("refine"), dict) and isinstance(d["refine"].get("uncertainty"), dict)
    u = d["refine"]["uncertainty"] if refined else fit.get("uncertainty")
    out = {"std": {}, "names": [], "corr": None, "cond": None, "sigma_px": None, "source": None, "notes": []}
    m = calib.distortion
    if isinstance(u, dict) and u.get("names") and u.get("std") is not None:
        try:
            names = [str(n) for n in u["names"]]
            std = np.asarray(u["std"], float).ravel()
            if std.size != len(names):
                raise ValueError("std and names differ in length")
            corr = u.get("correlation")
            corr = None if corr is None else np.asarray(corr, float)
            if corr is not None and corr.shape != (len(names), len(names)):
                corr = None
            s_fit = u.get("scale_px", fit.get("scale_during_fit"))  # lenscal >= 0.1 stores it on the model's scale
            if isinstance(m, PolynomialModel) and _isnum(s_fit) and s_fit > 0 and m.scale[0] == m.scale[1] \
                    and abs(m.scale[0] / s_fit - 1) > 1e-12:
                f = float(m.scale[0]) / float(s_fit)
                for i, n in enumerate(names):
                    if n.startswith("k") and n[1:].isdigit():
                        std[i] *= f ** (2 * int(n[1:]))
                    elif n[:1] in ("p", "s") and n[1:].isdigit():
                        std[i] *= f
                out["notes"].append(f"standard deviations re-expressed from the fit's normalisation scale "
                                    f"{float(s_fit):.6g} px to the model's {float(m.scale[0]):.6g} px")
            out.update(std=dict(zip(names, std.tolist())), names=names, corr=corr,
                       cond=float(u["condition_number"]) if _isnum(u.get("condition_number")) else None,
                       sigma_px=float(u["sigma_px"]) if _isnum(u.get("sigma_px")) else None,
                       source=("full joint refinement" if refined else "distortion fit")
                       + " (Gauss-Newton covariance, residual variance from the fit)")
            if isinstance(d.get("refine"), dict) and not refined:
                out["notes"].append("these come from the distortion fit before the full joint refinement "
                                    "(refine='full'); the refined parameters may differ by about that much")
        except (TypeError, ValueError, KeyError) as e:
            out["notes"].append(f"diagnostics.distortion_fit.uncertainty is unreadable ({_esc(e)})")
    elif isinstance(d.get("std"), dict):
        std = {str(k): float(v) for k, v in d["std"].items() if _isnum(v)}
        out.update(std=std, names=list(std), source="the method's own standard deviations (diagnostics.std)")
    return out


_POLY_MEANING = {"k": "radial, term x&middot;r<sup>{e}</sup>", "p1": "tangential (decentring), "
                 "(3x&sup2;+y&sup2;, 2xy)", "p2": "tangential (decentring), (2xy, x&sup2;+3y&sup2;)",
                 "s1": "thin prism, (r&sup2;, 0)", "s2": "thin prism, (0, r&sup2;)"}
_CV_MEANING = {"k1": "radial numerator, r&sup2;", "k2": "radial numerator, r<sup>4</sup>",
               "k3": "radial numerator, r<sup>6</sup>", "k4": "radial denominator, r&sup2;",
               "k5": "radial denominator, r<sup>4</sup>", "k6": "radial denominator, r<sup>6</sup>",
               "p1": "tangential, (2xy, r&sup2;+2y&sup2;)", "p2": "tangential, (r&sup2;+2x&sup2;, 2xy)",
               "s1": "thin prism, u: r&sup2;", "s2": "thin prism, u: r<sup>4</sup>",
               "s3": "thin prism, v: r&sup2;", "s4": "thin prism, v: r<sup>4</sup>"}


def _meaning(model, name):
    if isinstance(model, PolynomialModel):
        if name.startswith("k"):
            return _POLY_MEANING["k"].format(e=2 * int(name[1:]))
        return _POLY_MEANING.get(name, "")
    if isinstance(model, OpenCVModel):
        return _CV_MEANING.get(name, "")
    return ""


def _corner_effects(model, size):
    """Per coefficient: the largest |d q / d coeff| (px per unit) over the four image corners."""
    w, h = size
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
    try:
        _, _, dth = model.forward(corners, jacobians=True)
    except (LenscalError, ValueError, FloatingPointError):
        return {}
    n = len(model.param_names)
    mag = np.hypot(dth[:, 0, :n], dth[:, 1, :n]).max(axis=0)
    return dict(zip(model.param_names, mag.tolist()))


def _distortion_field(calib, size, nx, ny):
    from .evaluation import image_grid
    q = image_grid(size, nx, ny)
    d = calib.undistort(q) - q
    return q, d


# ============================================================================ figures
def _fig_coverage(obs, test, size):
    from matplotlib import colormaps
    from scipy.spatial import ConvexHull
    w, h = size
    fig = _figure(10.5, 4.0)
    ax, ax2 = fig.subplots(1, 2)
    cmap = colormaps["tab20"]
    for j, v in enumerate(obs.views):
        q = v.corners[v.valid]
        c = cmap(j % 20)
        ax.plot(q[:, 0], q[:, 1], ".", ms=1.5, color=c)
        if len(q) >= 3:
            try:
                hull = q[ConvexHull(q).vertices]
                ax.fill(hull[:, 0], hull[:, 1], fc=c, ec=c, alpha=0.12, lw=0.8)
            except Exception:  # qhull: collinear corners
                pass
    if test is not None:
        first = True
        for v in test.views:
            q = v.corners[v.valid]
            if len(q) >= 3:
                try:
                    hull = q[ConvexHull(q).vertices]
                except Exception:
                    continue
                hh = np.vstack([hull, hull[:1]])
                ax.plot(hh[:, 0], hh[:, 1], "--", color="0.35", lw=0.9, label="test views" if first else None)
                first = False
    allq = np.concatenate([v.corners[v.valid] for v in obs.views])
    if len(allq) >= 3:
        try:
            hull = allq[ConvexHull(allq).vertices]
            hh = np.vstack([hull, hull[:1]])
            ax.plot(hh[:, 0], hh[:, 1], "k-", lw=1.6, label="hull of all training corners")
        except Exception:
            pass
    _image_axes(ax, size)
    ax.set_title(f"{len(obs)} training views, {len(allq)} corners")
    ax.legend(loc="lower right", fontsize=7, framealpha=0.8)
    # corner density per cell
    nxc, nyc = _cells(size)
    H, _, _ = np.histogram2d(allq[:, 0], allq[:, 1], bins=[nxc, nyc], range=[[-0.5, w - 0.5], [-0.5, h - 0.5]])
    Hm = np.ma.masked_equal(H.T, 0)
    im = ax2.imshow(Hm, extent=(-0.5, w - 0.5, h - 0.5, -0.5), origin="upper",
                    cmap=colormaps["viridis"].with_extremes(bad="#f4c7c3"), interpolation="nearest")
    _image_axes(ax2, size)
    ax2.set_title(f"corners per cell ({nxc}x{nyc} cells; empty = pink)")
    fig.colorbar(im, ax=ax2, shrink=0.85, label="training corners")
    return fig, H


def _cells(size):
    w, h = size
    nxc = 16
    nyc = max(2, int(round(nxc * h / w)))
    return nxc, nyc


def _quiver(ax, q, r, exag, ref_px, *, color="C3", width=0.003, key=True):
    Q = ax.quiver(q[:, 0], q[:, 1], r[:, 0], r[:, 1], angles="xy", scale_units="xy", scale=1.0 / exag,
                  color=color, width=width, headwidth=3.5, headlength=4)
    if key:
        ax.quiverkey(Q, 0.80, 1.025, ref_px, f"{ref_px:g} px (x{exag:g})", labelpos="E", coordinates="axes",
                     fontproperties={"size": 8})
    return Q


def _exaggeration(r_all, size, frac):
    """A 1-2-5 exaggeration that draws the 95th-percentile residual at ``frac`` of the image width."""
    d = np.hypot(r_all[:, 0], r_all[:, 1]) if len(r_all) else np.zeros(0)
    p95 = float(np.percentile(d, 95)) if d.size else 0.0
    if p95 <= 0:
        return 1.0, 1.0
    exag = _nice_down(frac * size[0] / p95)
    return exag, _nice_down(p95 * 2)


def _stride(board, n_views, max_arrows):
    """Board mask keeping every s-th corner along rows and columns, s the smallest stride that
    leaves at most ``max_arrows`` arrows over ``n_views`` views (s = 1 keeps all)."""
    s = 1
    while n_views * math.ceil(board.rows / s) * math.ceil(board.cols / s) > max_arrows:
        s += 1
    r, c = np.divmod(np.arange(board.size), board.cols)
    return s, (r % s == 0) & (c % s == 0)


def _fig_residuals_overall(sets, size, exag, ref_px, centre, keep):
    n = len(sets)
    fig = _figure(5.2 * n + 3.6, 3.9)
    axes = fig.subplots(1, n + 1, width_ratios=[1.35] * n + [1.0])
    for ax, (label, res, colour) in zip(axes[:n], sets):
        q, r = _stack(res)
        _image_axes(ax, size)
        qt, rt = _stack({k: (a[keep], b[keep]) for k, (a, b) in res.items()})
        if len(qt):
            _quiver(ax, qt, rt, exag, ref_px, color=colour, width=0.0025)
        ax.set_title(f"{label}: {len(q)} corners, RMS {_f(_rms(r), '.3g')} px", fontsize=10, loc="left")
    ax = axes[n]
    for label, res, colour in sets:
        q, r = _stack(res)
        if not len(q):
            continue
        rad = q - centre
        rn = np.hypot(rad[:, 0], rad[:, 1])
        u = rad / np.where(rn > 0, rn, 1)[:, None]
        radial = np.sum(r * u, axis=1)
        ax.plot(rn, radial, ".", ms=1.5, color=colour, alpha=0.35)
        edges = np.linspace(0, rn.max() + 1e-9, 13)
        idx = np.digitize(rn, edges) - 1
        mids, means = [], []
        for b in range(len(edges) - 1):
            sel = idx == b
            if sel.sum() >= 5:
                mids.append(0.5 * (edges[b] + edges[b + 1]))
                means.append(radial[sel].mean())
        ax.plot(mids, means, "-o", ms=3, color=colour, lw=1.5, label=f"{label}: binned mean")
    ax.axhline(0, color="0.4", lw=0.8)
    ax.set_xlabel("distance from the distortion centre (px)")
    ax.set_ylabel("radial residual (px, + = outward)")
    ax.set_title("radial component vs radius", fontsize=10)
    ax.legend(fontsize=7, loc="best")
    return fig


def _fig_residual_views(entries, size, exag, ref_px, keep):
    """Small multiples: one image-frame panel per view with its residual arrows (corners ``keep``)."""
    n = len(entries)
    ncol = min(6, n)
    nrow = int(math.ceil(n / ncol))
    w, h = size
    pw = 1.75
    fig = _figure(pw * ncol, pw * h / w * nrow + 0.35 * nrow + 0.3)
    axes = np.atleast_1d(fig.subplots(nrow, ncol)).ravel()
    for ax in axes[n:]:
        ax.set_axis_off()
    for ax, (name, split, q, r) in zip(axes, entries):
        ok = np.all(np.isfinite(q), 1) & np.all(np.isfinite(r), 1)
        rms = _rms(r[ok])
        ok &= keep
        _image_axes(ax, size, labels=False)
        colour = _TRAIN_COLOUR if split == "train" else _TEST_COLOUR
        if ok.any():
            ax.quiver(q[ok, 0], q[ok, 1], r[ok, 0], r[ok, 1], angles="xy", scale_units="xy", scale=1.0 / exag,
                      color=colour, width=0.006, headwidth=3, headlength=3.5)
        ax.set_title(f"{name[:18]} {rms if rms is not None else float('nan'):.2g} px", fontsize=8, color=colour,
                     pad=2)
    return fig


def _fig_distortion(calib, size, unc):
    w, h = size
    nxf = 81
    nyf = max(9, int(round(nxf * h / w)))
    qf, df = _distortion_field(calib, size, nxf, nyf)
    mag = np.hypot(df[:, 0], df[:, 1]).reshape(nyf, nxf)
    U = qf[:, 0].reshape(nyf, nxf)
    V = qf[:, 1].reshape(nyf, nxf)
    nxa = 17
    nya = max(5, int(round(nxa * h / w)))
    qa, da = _distortion_field(calib, size, nxa, nya)
    oka = np.all(np.isfinite(da), 1)
    fig = _figure(7.6, 7.6 * h / w * 0.86 + 0.6)
    ax = fig.subplots()
    stats = {"failed": int((~np.isfinite(mag)).sum()), "points": int(mag.size)}
    finite = np.isfinite(mag)
    if finite.any():
        from matplotlib.ticker import MaxNLocator
        mm = np.ma.masked_invalid(mag)
        levels = MaxNLocator(nbins=10).tick_values(0, float(mag[finite].max()))
        cf = ax.contourf(U, V, mm, levels=levels, cmap="magma_r", alpha=0.85)
        cs = ax.contour(U, V, mm, levels=levels[1:-1], colors="k", linewidths=0.5)
        ax.clabel(cs, fmt="%g px", fontsize=7)
        fig.colorbar(cf, ax=ax, shrink=0.8, label="|U(q) - q| (px)")
        stats.update(max=float(mag[finite].max()), mean=float(mag[finite].mean()),
                     corner=float(np.nanmax(mag[[0, 0, -1, -1], [0, -1, 0, -1]])),
                     centre_img=float(mag[nyf // 2, nxf // 2]))
        amag = np.hypot(*da[oka].T)
        cell = (w - 1) / (nxa - 1)
        if amag.size and amag.max() > 0:
            # the typical arrow about a grid cell long, the longest at most 2.5 cells
            typical = float(np.percentile(amag, 75)) or float(amag.max())
            exag = min(_nice_down(cell / typical), _nice_down(2.5 * cell / float(amag.max())))
        else:
            exag = 1.0
        ax.quiver(qa[oka, 0], qa[oka, 1], da[oka, 0], da[oka, 1], angles="xy", scale_units="xy",
                  scale=1.0 / exag, color="#1f4e99", width=0.0022)
        stats["arrow_scale"] = exag
    m = calib.distortion
    c = m.centre
    ic = ((w - 1) / 2.0, (h - 1) / 2.0)
    ax.plot(*ic, "x", color="k", ms=9, mew=2, label=f"image centre ({ic[0]:.1f}, {ic[1]:.1f})")
    ax.plot(*c, "+", color="#00a000", ms=14, mew=2.2, label=f"distortion centre ({c[0]:.1f}, {c[1]:.1f})")
    if _has_K(calib):
        K = np.asarray(calib.camera_matrix)
        ax.plot(K[0, 2], K[1, 2], "o", mfc="none", mec="#c000c0", ms=9, mew=1.6,
                label=f"principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f})")
    ell = _centre_ellipse(unc, c)
    if ell is not None:
        ax.plot(ell[:, 0], ell[:, 1], "-", color="#00a000", lw=1.2, label="distortion centre, 3σ ellipse")
    _image_axes(ax, size)
    fig.legend(loc="outside lower center", ncol=2, fontsize=8, frameon=False)
    return fig, stats


def _centre_ellipse(unc, c, k=3.0):
    s = unc.get("std") or {}
    if "u0" not in s or "v0" not in s:
        return None
    su, sv = s["u0"], s["v0"]
    rho = 0.0
    if unc.get("corr") is not None and "u0" in unc["names"] and "v0" in unc["names"]:
        rho = float(unc["corr"][unc["names"].index("u0"), unc["names"].index("v0")])
    C = np.array([[su * su, rho * su * sv], [rho * su * sv, sv * sv]])
    if not np.all(np.isfinite(C)):
        return None
    ev, V = np.linalg.eigh(C)
    t = np.linspace(0, 2 * np.pi, 73)
    pts = (V @ (np.sqrt(np.clip(ev, 0, None))[:, None] * np.vstack([np.cos(t), np.sin(t)]))).T * k
    return pts + np.asarray(c)


def _fig_view_bars(rows):
    n = len(rows)
    fig = _figure(min(11.0, 2.0 + 0.32 * n), 3.0)
    ax = fig.subplots()
    x = np.arange(n)
    vals = [r["rms"] if _isnum(r["rms"]) else 0.0 for r in rows]
    cols = [_TRAIN_COLOUR if r["split"] == "train" else _TEST_COLOUR for r in rows]
    ax.bar(x, vals, color=cols, width=0.75)
    fit = [(i, r["fit_rms"]) for i, r in enumerate(rows) if _isnum(r.get("fit_rms"))]
    if fit:
        ax.plot([i for i, _ in fit], [v for _, v in fit], "kD", ms=3.5, label="fit RMS (diagnostics)")
    ax.plot([], [], "s", color=_TRAIN_COLOUR, label="train")
    if any(r["split"] == "test" for r in rows):
        ax.plot([], [], "s", color=_TEST_COLOUR, label="test")
    ax.set_xticks(x)
    ax.set_xticklabels([r["name"][:14] for r in rows], rotation=90, fontsize=7)
    ax.set_ylabel("reprojection RMS (px)")
    ax.set_xlim(-0.6, n - 0.4)
    fig.legend(loc="outside upper right", fontsize=7, ncol=3, frameon=False)
    return fig


def _fig_corr(names, corr):
    n = len(names)
    s = 1.2 + 0.45 * n
    fig = _figure(s + 0.9, s)
    ax = fig.subplots()
    im = ax.imshow(corr, vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(n))
    ax.set_yticks(range(n))
    ax.set_xticklabels(names, fontsize=8)
    ax.set_yticklabels(names, fontsize=8)
    if n <= 14:
        for i in range(n):
            for j in range(n):
                v = corr[i, j]
                ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=7 if n <= 8 else 5,
                        color="w" if abs(v) > 0.6 else "k")
    fig.colorbar(im, ax=ax, shrink=0.8, label="correlation")
    return fig


def _fig_map(size, q, val, title, label, shape, cmap="viridis"):
    w, h = size
    ny, nx = shape
    fig = _figure(5.6, 5.6 * h / w * 0.9 + 0.5)
    ax = fig.subplots()
    Z = np.ma.masked_invalid(val.reshape(ny, nx))
    im = ax.pcolormesh(q[:, 0].reshape(ny, nx), q[:, 1].reshape(ny, nx), Z, shading="nearest", cmap=cmap)
    _image_axes(ax, size)
    ax.set_title(title, fontsize=10)
    fig.colorbar(im, ax=ax, shrink=0.85, label=label)
    return fig


def _fig_truth_field(calib, truth, size):
    from .evaluation import field_error
    nx = 33
    ny = max(5, int(round(nx * size[1] / size[0])))
    fe = field_error(calib.distortion, truth["distortion"], size, nx=nx, ny=ny)
    from .evaluation import image_grid
    q = image_grid(size, nx, ny)
    r = fe["residual"]
    d = np.hypot(r[:, 0], r[:, 1])
    fig = _fig_map(size, q, d, "residual field vs truth (after the best homography)", "px", (ny, nx), "magma_r")
    ax = fig.axes[0]
    ok = np.isfinite(d)
    if ok.any() and d[ok].max() > 0:
        exag = _nice_down(0.9 * (size[0] - 1) / (nx - 1) / d[ok].max())
        ax.quiver(q[ok, 0], q[ok, 1], r[ok, 0], r[ok, 1], angles="xy", scale_units="xy", scale=1.0 / exag,
                  color="#1f4e99", width=0.003)
        ax.set_title(f"residual field vs truth, arrows x{exag:g}", fontsize=10)
    return fig


# ============================================================================ images
def _image_paths(images, view_names):
    """Up to two image files: views named like the file first, then in name order."""
    if images is None:
        return [], []
    if isinstance(images, (str, Path)) or hasattr(images, "__fspath__"):
        folder = Path(images)
        if not folder.exists():
            raise InputError(f"images folder '{folder}' does not exist")
        if not folder.is_dir():
            raise InputError(f"--images '{folder}' is not a folder")
        paths = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
    else:
        try:
            paths = [Path(p) for p in images]
        except TypeError:
            raise InputError("`images` must be a folder or a list of image files") from None
    notes = []
    if not paths:
        notes.append("no image files (" + ", ".join(IMAGE_EXTENSIONS) + ") were found")
    names = set(view_names)
    matched = [p for p in paths if p.name in names or p.stem in names or str(p) in names]
    rest = [p for p in paths if p not in matched]
    return (matched + rest)[:_MAX_IMAGES], notes


def _view_for_path(p, obs_sets):
    for label, o in obs_sets:
        if o is None:
            continue
        for v in o.views:
            if v.name in (p.name, p.stem, str(p)):
                return label, v
    return None, None


def _images_section(calib, paths, notes, obs_sets):
    parts = []
    try:
        from .remap import undistort_image, undistort_maps
    except ImportError as e:
        return _note(f"undistortion of images is not available in this installation ({_esc(e)})")
    try:
        from .images import read_image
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


def _fig_image_pair(calib, img, und, view, maps):
    h, w = img.shape[:2]
    fig = _figure(9.0, 9.0 / 2 * h / w + 0.35)
    a, b = fig.subplots(1, 2)
    for ax, im, t in ((a, img, "captured"), (b, und, "undistorted")):
        ax.imshow(im, cmap="gray", vmin=0, vmax=255, interpolation="antialiased")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(t, fontsize=9)
    if view is not None:
        q = view.corners[view.valid]
        a.plot(q[:, 0], q[:, 1], "o", ms=2.2, mew=0, color="#ff2020")
        qi = calib.undistort(q)
        Kn = np.asarray(maps.camera_matrix, float)
        Kr = np.asarray(calib.camera_matrix, float) if calib.camera_matrix is not None else np.eye(3)
        A = Kn @ np.linalg.inv(Kr)
        hq = np.column_stack([qi, np.ones(len(qi))]) @ A.T
        qo = hq[:, :2] / hq[:, 2:3]
        b.plot(qo[:, 0], qo[:, 1], "o", ms=2.2, mew=0, color="#00c000")
        b.set_xlim(-0.5, maps.size[0] - 0.5)
        b.set_ylim(maps.size[1] - 0.5, -0.5)
    return fig


# ============================================================================ the page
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
.tile .v{font-size:20px;font-weight:600}.tile .k{font-size:12px;color:#555}
.note{color:#444;font-size:13px}.warn{color:#8a4b00;background:#fff4e0;border-left:4px solid #f0a030;padding:4px 10px}
.meta{color:#555;font-size:13px}.bad{color:#b00000;font-weight:600}
.scroll{max-height:520px;overflow:auto;display:inline-block;border:1px solid #e2e4e8}
.scroll table{margin:0}
"""


def _tile(value, key):
    return f'<div class="tile"><div class="v">{value}</div><div class="k">{key}</div></div>'


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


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
    from .evaluation import training_region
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
    out += _table(["coverage", "value"], [
        ["image area inside the hull of all training corners", f"{100 * hull_frac:.1f}%"],
        [f"cells ({nxc}x{nyc}) holding at least one corner", f"{100 * float((counts > 0).mean()):.1f}%"],
        ["corner cells of the image holding corners", f"{sum(int(k > 0) for k in corner_cells)} of 4"],
        ["training corners (detected / board points x views)", f"{n_corners} / {obs.board.size * len(obs)}"]])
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
    out += _fig_html(_fig_residuals_overall(sets, size, exag, ref_px, c.model.centre, keep_all), "residual vectors",
                     f"Residual vectors of all corners{thin}, and their radial component against the distance "
                     "from the distortion centre: a systematic trend away from 0 means the radial model is of too "
                     "low an order or the centre is off.")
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


def _section_distortion(c):
    w, h = c.size
    m, unc = c.model, c.unc
    fig, st = _fig_distortion(c.calib, c.size, unc)
    c.facts["max_distortion"] = st.get("max")
    out = _note(f"Displacement <i>U</i>(q) &minus; q from a captured pixel q to its ideal (undistorted) pixel, over "
                f"the whole {w}x{h} image ({_esc(m.name)} model, closed form in the {_esc(m.closed_form)} "
                f"direction). Contours: magnitude in px; arrows: the displacement, x{st.get('arrow_scale', 1):g}.")
    out += _fig_html(fig, "distortion field",
                     "Distortion magnitude (contours, px) and displacement arrows; green +: distortion centre "
                     "(with its 3&sigma; ellipse when the uncertainty is known), x: image centre, circle: "
                     "principal point of K.")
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
    if st.get("failed"):
        rows.append(["grid pixels where the model could not be inverted",
                     f'<span class="bad">{st["failed"]} of {st["points"]}</span>'])
        c.warnings.append(f"the model cannot be inverted at {st['failed']} of {st['points']} grid pixels of the "
                          "image (beyond a fold of the polynomial?)")
    return out + _table(["distortion", "value"], rows)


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
    if c.truth is not None:
        out += _truth_block(c)
    return out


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
    total = sum(abs(v) * eff[k] for k, v in m.params().items() if _isnum(eff.get(k)))
    biggest = c.facts.get("max_distortion")
    if _isnum(biggest) and total > 10 * max(biggest, 1.0):
        c.warnings.append(f"the distortion coefficients largely cancel each other (their separate effects at the "
                          f"image corner add up to {total:.3g} px for a distortion of at most {biggest:.3g} px): "
                          "individually they mean little")
    scale = f"{m.scale[0]:.6g}" + (f" x {m.scale[1]:.6g}" if m.scale[0] != m.scale[1] else "")
    rows = []
    for name, val in m.params().items():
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
    label = "test" if c.test is not None else "train"
    tiles.append(_tile(_f(_get(last, "nce", "mean"), ".3g"), f"{label} NCE"))
    tiles.append(_tile(_f(_get(last, "straightness", "rms_px"), ".3g", "px"), f"{label} straightness RMS"))
    if c.truth is not None:
        tiles.append(_tile(_f(c.facts.get("field_rms"), ".3g", "px"), "field error vs truth (RMS)"))
    tiles.append(_tile(_f(c.facts.get("max_distortion"), ".3g", "px"), "largest distortion"))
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
                images=None, title: str | None = None, sources: dict | None = None) -> str:
    """The HTML report of ``calib`` with its training observations ``obs``, as one string.

    ``test``: held-out observations (same board and image size); ``truth``: the ground truth of a
    simulation (anything :func:`lenscal.evaluation.as_truth` takes) for the field and parameter
    errors; ``images``: a folder (or a list of image files) of which up to two are shown
    undistorted, views named like the files first; ``title``; ``sources``: {label: file name} listed
    under the title. Observations or truth of another board or image size -> InputError.
    """
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise LenscalError("the report needs matplotlib: pip install 'lenscal[plots]'") from None
    t = _check_inputs(calib, obs, test, truth)
    paths, img_notes = _image_paths(images, obs.names + (test.names if test is not None else []))
    c = _Ctx(calib, obs, test, t)
    if calib.poses:
        unknown = [n for n in obs.names if n not in calib.poses]
        if unknown:
            c.warnings.append(f"{len(unknown)} of {len(obs)} views of the observations are not among the model's "
                              f"training views (e.g. {unknown[0]!r}): are these the observations it was "
                              "calibrated on?")
    sec = {"coverage": _section_coverage(c), "residuals": _section_residuals(c),
           "distortion": _section_distortion(c), "views": _section_views(c), "metrics": _section_metrics(c),
           "parameters": _section_parameters(c), "exports": _section_exports(c)}
    if images is not None:
        sec["images"] = _images_section(calib, paths, img_notes, (("train", obs), ("test", test)))
    sec["summary"] = _section_summary(c)  # last: it shows what the others found

    from . import __version__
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


def _section_exports(c):
    from .export import convert_to_opencv
    calib, size = c.calib, c.size
    if not _has_K(calib):
        return _note("The model has no camera matrix K: it can only be exported as lenscal JSON "
                     "(OpenCV and ROS need K).")
    rows, convs = [], []
    counts = [(5, "OpenCV YAML; ROS camera_info plumb_bob"), (8, "OpenCV YAML; ROS camera_info rational_polynomial")]
    if isinstance(c.model, OpenCVModel) and c.model.config["n"] not in (5, 8):
        counts.append((c.model.config["n"], "OpenCV YAML" + ("; ROS camera_info plumb_bob"
                                                           if c.model.config["n"] == 4 else "")))
    for n, formats in counts:
        conv, err = _safe(convert_to_opencv, calib, coefficients=n)
        if conv is None:
            rows.append([str(n), _esc(formats), "&mdash;", "&mdash;", "&mdash;", "", _esc(err)])
            continue
        convs.append(conv)
        bad = conv.max_px > _WARN_CONVERSION_PX
        rows.append([f"{n} ({' '.join(conv.model.param_names)})", _esc(formats), _f(conv.rms_px, ".3g"),
                     (f'<span class="bad">{_f(conv.max_px, ".3g")}</span>' if bad else _f(conv.max_px, ".3g")),
                     _f(conv.max_ideal_px, ".3g"), "exact" if conv.exact else "fitted",
                     _esc(", ".join(f"{k}={v:.5g}" for k, v in conv.model.params().items()))])
    out = _table(["OpenCV coefficients", "used by", "RMS px", "max px", "max ideal px", "", "coefficients"], rows,
                 left=(0, 1, 5, 6))
    out += _note("Error of the exported OpenCV model against this calibration at <i>every</i> pixel of the image: "
                 "|D<sub>cv</sub>(U(q)) &minus; q| in the captured image (RMS, max) and "
                 "|U<sub>cv</sub>(q) &minus; U(q)| in the ideal image (max ideal); K is kept. The lenscal JSON model is exact. "
                 f"Red: above {_WARN_CONVERSION_PX} px.")
    if convs:
        best = min(convs, key=lambda cv: cv.max_px)
        c.facts["export_max"] = best.max_px
        if best.max_px > _WARN_CONVERSION_PX:
            c.warnings.append(f"the OpenCV/ROS exports differ from this model by up to {best.max_px:.2g} px "
                              "somewhere in the image; use the lenscal model where that matters")
        conv = convs[0]
        if not conv.exact:
            from .evaluation import image_grid
            nx = 81
            ny = max(5, int(round(nx * size[1] / size[0])))
            q = image_grid(size, nx, ny)
            e = np.hypot(*(conv.model.forward(calib.undistort(q)) - q).T)
            out += _fig_html(_fig_map(size, q, e, f"OpenCV {conv.n}-coefficient export: error", "px", (ny, nx),
                                      "magma_r"), "conversion error map",
                             f"Where the {conv.n}-coefficient OpenCV export differs from the model "
                             "(captured-image px).")
    return out


def write_report(calib: Calibration, obs: Observations, path, **options) -> Path:
    """Write :func:`make_report` (``options`` as there) to ``path``, atomically; returns the path."""
    page = make_report(calib, obs, **options)
    write_atomic(path, page)
    return Path(path)


# ============================================================================ CLI
def _cmd_report(args) -> int:
    from .calibration import load_model
    from .observations import load_observations
    calib = load_model(args.model)
    obs = load_observations(args.observations)
    test = load_observations(args.test) if args.test else None
    truth = None
    if args.truth:
        from .evaluation import as_truth
        truth = as_truth(str(args.truth))
    sources = {"model": args.model, "observations": args.observations, "test": args.test, "truth": args.truth,
               "images": args.images}
    path = write_report(calib, obs, args.output, test=test, truth=truth, images=args.images, title=args.title,
                        sources=sources)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)", file=sys.stderr)
    return 0


def register_cli(subparsers) -> None:
    """Add ``lenscal report`` to the CLI's subparsers."""
    p = subparsers.add_parser("report", help="one self-contained HTML page of a calibration",
                              description="Write one self-contained HTML page (figures embedded) showing a "
                              "calibration: coverage of the image, residuals, the distortion field, per-view "
                              "errors, train/test metrics, parameters with their uncertainty, and the error of "
                              "the OpenCV/ROS exports.")
    p.add_argument("--model", required=True, metavar="FILE", help="lenscal.model/1 file")
    p.add_argument("--observations", required=True, metavar="FILE",
                   help="the training observations (lenscal.observations/1)")
    p.add_argument("--test", metavar="FILE", help="held-out observations to evaluate on")
    p.add_argument("--truth", metavar="FILE", help="lenscal.truth/1 file of a simulation (field and parameter errors)")
    p.add_argument("--images", metavar="DIR", help="folder of the calibration images: one or two are shown undistorted")
    p.add_argument("--title", help="page title")
    p.add_argument("--output", required=True, metavar="FILE", help="HTML file to write")
    p.set_defaults(run=_cmd_report)
