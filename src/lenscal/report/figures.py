"""The report's figures: matplotlib ``Figure`` objects on their own Agg canvas (pyplot and the global
backend are never touched), as PNG bytes or ``<img>`` tags. The only module that imports matplotlib."""
from __future__ import annotations

import base64
import io
import json
import math

import numpy as np

from .._io import write_atomic
from .analysis import _cells, _distortion_field, _has_K, _nice_down, _rms, _stack
from .markup import _esc, _f, _isnum

_DPI = 80


_TRAIN_COLOUR, _TEST_COLOUR = "#1f77b4", "#ff7f0e"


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


def _quiver(ax, q, r, exag, ref_px, *, color="C3", width=0.003, key=True):
    Q = ax.quiver(q[:, 0], q[:, 1], r[:, 0], r[:, 1], angles="xy", scale_units="xy", scale=1.0 / exag,
                  color=color, width=width, headwidth=3.5, headlength=4)
    if key:
        ax.quiverkey(Q, 0.80, 1.025, ref_px, f"{ref_px:g} px (x{exag:g})", labelpos="E", coordinates="axes",
                     fontproperties={"size": 8})
    return Q


def _fig_residuals_overall(sets, size, exag, ref_px, centre, keep, marks=None):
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
    if marks is not None and len(marks):
        axes[0].plot(marks[:, 0], marks[:, 1], "x", color="red", ms=6, mew=1.5)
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
        top = float(mag[finite].max())
        # a wide lens's displacement grows without bound towards 90 degrees: the scale then stops at
        # the 95th percentile (the rest in the "over" colour), else the whole field is one pale colour
        p95 = float(np.percentile(mag[finite], 95))
        shown = p95 if top > 4 * p95 else top
        mm = np.ma.masked_invalid(mag)
        levels = MaxNLocator(nbins=10).tick_values(0, shown)
        cf = ax.contourf(U, V, mm, levels=levels, cmap="magma_r", alpha=0.85,
                         extend="max" if shown < top else "neither")
        cs = ax.contour(U, V, mm, levels=levels[1:-1], colors="k", linewidths=0.5)
        ax.clabel(cs, fmt="%g px", fontsize=7)
        fig.colorbar(cf, ax=ax, shrink=0.8, label="|U(q) - q| (px)" + (f", above {shown:.3g}: the arrow's colour"
                                                                      if shown < top else ""))
        corners = mag[[0, 0, -1, -1], [0, -1, 0, -1]]
        stats.update(max=top, mean=float(mag[finite].mean()),
                     corner=float(corners[np.isfinite(corners)].max()) if np.isfinite(corners).any() else None,
                     centre_img=float(mag[nyf // 2, nxf // 2]), scale_top=shown)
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
    if not finite.all():  # no ray there (beyond the model's field of view) or no inverse: grey
        ax.contourf(U, V, (~finite).astype(float), levels=[0.5, 1.5], colors=["#bbbbbb"])
        ax.fill([], [], color="#bbbbbb", label="no ray (beyond the model's field of view) or no inverse")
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


def _map_grid(size, nx):
    """The pixels ((nx * ny), 2) of a map over the image, ``nx`` columns and rows in the image's
    aspect (at least 5), with its shape ``(ny, nx)``."""
    from ..evaluation import image_grid
    ny = max(5, int(round(nx * size[1] / size[0])))
    return image_grid(size, nx, ny), (ny, nx)


def _fig_field_std(size, q, std, shape, hull, title="field uncertainty (noise only), px"):
    """A map px over the image with contours (by default the predicted std of each pixel's
    undistorted position, up to a homography) and the training boards' hull (None: not drawn)."""
    fig = _fig_map(size, q, std, title, "px", shape, "magma_r")
    ax = fig.axes[0]
    ok = np.isfinite(std)
    if ok.sum() > 3 and np.nanmax(std) > np.nanmin(std):
        ny, nx = shape
        levels = np.unique(np.round(np.quantile(std[ok], [0.25, 0.5, 0.75, 0.9, 0.97]), 4))
        cs = ax.contour(q[:, 0].reshape(ny, nx), q[:, 1].reshape(ny, nx), np.ma.masked_invalid(std.reshape(ny, nx)),
                        levels=levels, colors="#1f4e99", linewidths=0.7)
        ax.clabel(cs, fontsize=7, fmt="%.3g")
    if hull is not None:
        hh = np.vstack([hull, hull[:1]])
        ax.plot(hh[:, 0], hh[:, 1], "-", color="#00a000", lw=1.6, label="training boards' hull")
        ax.legend(loc="lower right", fontsize=8, framealpha=0.8)
    return fig


def _spread_map_html(model, size, obs, spread):
    """The figure (HTML) of the farthest tied member's distance from the parametric choice
    (``model``, or its base under a residual field) over the image, px of the captured image
    (:func:`lenscal.methods.spread.ray_distances`, the homography fitted inside the boards' hull:
    the table's whole-image numbers fit it over the whole image), with the hull; "" when it cannot
    be drawn."""
    from ..errors import EstimationError, InputError
    from ..evaluation import training_region
    from ..methods.spread import ray_distances
    from ..models import SplineModel, model_from_dict
    from ..uncertainty import hull_pixels
    far = next((r for r in spread["members"] if r["model"] == spread.get("farthest")), None)
    if far is None or not far.get("distortion"):
        return ""
    chosen = model.base_model if isinstance(model, SplineModel) else model
    q, shape = _map_grid(size, 65)
    try:
        hull = training_region(obs)
        d = ray_distances(chosen, model_from_dict(far["distortion"]), q, gauge=hull_pixels(size, hull))
    except (InputError, EstimationError):
        return ""
    if d is None:
        return ""
    about = spread.get("about") or "the chosen model"
    return _fig_html(_fig_field_std(size, q, d, shape, hull, title=f"model spread: {far['model']}, px"),
                     "model spread", f"Where {_esc(far['model'])} puts each pixel's ray, px from where "
                     f"{_esc(about)} puts it, after the homography that best matches the two inside the "
                     "training boards' hull (green): they agree where the boards were and part beyond.")


def _fig_truth_field(calib, truth, size):
    from ..evaluation import field_error
    q, (ny, nx) = _map_grid(size, 33)
    fe = field_error(calib.distortion, truth["distortion"], size, nx=nx, ny=ny)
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


_METHOD_COLOURS = {"mldc": "tab:blue", "hmldc": "tab:green", "fccm": "tab:red", "nmldc": "tab:orange"}


def plot_sweep(result, path, metric_base, ylabel, xk, xlabel, *, sides=("test", "train"), stat="mean",
               logy=False) -> bool:
    """The plot of an experiment sweep (:class:`lenscal.experiments.SweepResult`) as a PNG at ``path``
    (its metadata as PNG text): ``metric_base`` against the summary's ``xk`` (axis label ``xlabel``),
    one panel per level; per method, test solid and train dashed (or one line per method when
    ``sides`` is None); linear y as the paper, or ``logy`` (values below 1e-3 of the largest are off
    the chart). Returns False when matplotlib is not installed."""
    try:  # a Figure on its own Agg canvas: pyplot and the global backend are never touched
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        return False
    levels = list(dict.fromkeys(s["level"] for s in result.summary))
    methods = list(dict.fromkeys(s["method"] for s in result.summary))
    fig = Figure(figsize=(5.2 * len(levels), 4.2))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(levels), squeeze=False)
    vals_all = []
    for ax, level in zip(axes[0], levels):
        for j, m in enumerate(methods):
            colour = _METHOD_COLOURS.get(m, f"C{j}")
            ss = sorted((s for s in result.summary if s["level"] == level and s["method"] == m and s[xk] is not None),
                        key=lambda s: s[xk])
            for side in (sides or (None,)):
                key = f"{metric_base}_{side}_{stat}" if side else f"{metric_base}_{stat}"
                pts = [(s[xk], s.get(key)) for s in ss if s.get(key) is not None]
                if not pts:
                    continue
                x, y = zip(*pts)
                vals_all.extend(y)
                label = f"{m} {side}" if side else m
                ax.plot(x, y, ls="--" if side == "train" else "-", marker="o" if side != "train" else "s",
                        ms=3.5, color=colour, label=label, lw=1.4)
        ax.set_title(f"{level} distortion")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        if result.experiment == "points":
            ax.set_xscale("log")
        ax.grid(True, alpha=0.3)
    pos = [v for v in vals_all if v and v > 0]
    if logy and pos:
        # robust range: a diverged trial (NCE 1e16) or an exact one (1e-10) must not flatten the rest
        top = min(max(pos), 1e3 * float(np.median(pos))) * 1.5
        bottom = max(min(pos) * 0.7, top * 1e-6)
        for ax in axes[0]:
            ax.set_yscale("log")
            ax.set_ylim(bottom, top)
            ax.set_ylabel(f"{ylabel}, log")
        off = [f"below {bottom:.1g}" for _ in [0] if bottom > min(pos)] + \
              [f"above {top:.1g}" for _ in [0] if top < max(pos)]
        if off:
            fig.text(0.995, 0.005, f"values {' and '.join(off)} are off the chart", ha="right", va="bottom",
                     fontsize=7, color="0.4")
    else:
        for ax in axes[0]:
            ax.set_ylim(bottom=0)
    if axes[0][-1].get_legend_handles_labels()[0]:
        axes[0][-1].legend(fontsize=7, ncol=2)
    m = result.meta
    fig.suptitle(f"lenscal experiment {result.experiment}: {stat} over {m['options'].get('trials')} trials, "
                 f"seed {m.get('seed')}", fontsize=9)
    fig.tight_layout()
    meta_txt = json.dumps({k: m.get(k) for k in ("experiment", "seed", "options", "versions", "wall_seconds",
                                                  "command")}, default=str)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, metadata={"Software": f"lenscal {m['versions'].get('lenscal')}",
                                                      "Description": meta_txt})
    write_atomic(path, buf.getvalue())
    return True
