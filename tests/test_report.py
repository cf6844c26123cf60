"""lenscal.report: the HTML page (structure, figures, no external resources, numbers taken from
lenscal.evaluation.metrics / lenscal.export), bad input, atomic output, the CLI command, and a real browser
(headless Chromium; skipped when no chromium binary is installed)."""
import argparse
import base64
import dataclasses
import os
import re
import shutil
import struct
import subprocess
import zlib
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from lenscal.board import Board
from lenscal.calibration import save_model
from lenscal.errors import InputError
from lenscal.methods import hmldc
from lenscal.observations import Observations, View, save_observations
from lenscal.cli.report import register_cli
from lenscal.report import SECTIONS, make_report, write_report
from lenscal.evaluation.synthetic import save_simulation, simulate

pytest.importorskip("matplotlib")  # the report's figures (extra "plots"; in "test" too)

BOARD = Board(rows=9, cols=12, spacing=20.0, unit="mm")  # small board: the whole module runs in seconds
VOID = {"img", "meta", "br", "hr", "input", "link", "source", "wbr", "col", "area", "base", "embed", "param",
        "track"}


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def sim():
    return simulate("hard", 0.1, rng=0, n_train=6, n_test=2, board=BOARD)


@pytest.fixture(scope="module")
def calib(sim):
    return hmldc(sim.train)


def _board_image(sim, k=0):
    """A rendered image of view k (a plain pattern if lenscal.evaluation.render is not there)."""
    try:
        from lenscal.evaluation.render import render_view
    except ImportError:
        w, h = sim.camera.image_size
        yy, xx = np.mgrid[0:h, 0:w]
        return (((xx // 40 + yy // 40) % 2) * 200 + 30).astype(np.uint8)
    v = sim.views[k]
    img, _ = render_view(sim.train.board, sim.camera.K, sim.camera.distortion, v["rvec"], v["tvec"],
                         sim.camera.image_size, supersample=1)
    return img


@pytest.fixture(scope="module")
def image_dir(sim, tmp_path_factory):
    d = tmp_path_factory.mktemp("images")
    cv2.imwrite(str(d / f"{sim.views[0]['name']}.png"), _board_image(sim))
    return d


@pytest.fixture(scope="module")
def page(calib, sim, image_dir):
    return make_report(calib, sim.train, test=sim.test, truth=sim, images=image_dir)


# ------------------------------------------------------------------------------ helpers
class _Page(HTMLParser):
    """Collects tags, attributes, section ids, images and the nesting errors of a page."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.stack, self.errors, self.tags, self.sections = [], [], [], []
        self.imgs, self.attrs, self.styles = [], [], []
        self._in_style = False
        self.text = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append(tag)
        self.attrs += [(tag, k, v or "") for k, v in attrs]
        if tag == "section":
            self.sections.append(a.get("id"))
        if tag == "img":
            self.imgs.append(a)
        if tag == "style":
            self._in_style = True
        if tag not in VOID:
            self.stack.append(tag)

    def handle_startendtag(self, tag, attrs):
        self.handle_starttag(tag, attrs)
        if tag not in VOID:
            self.stack.pop()

    def handle_endtag(self, tag):
        if tag == "style":
            self._in_style = False
        if tag in VOID:
            return
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes <{self.stack[-1] if self.stack else None}>")
            if tag in self.stack:
                while self.stack.pop() != tag:
                    pass
            return
        self.stack.pop()

    def handle_data(self, data):
        (self.styles if self._in_style else self.text).append(data)


def _parse(text):
    p = _Page()
    p.feed(text)
    p.close()
    return p


def _png_info(data: bytes):
    """(width, height) of a PNG after checking its signature, every chunk's CRC, IHDR first, IEND
    last and that the IDAT stream inflates to the expected size."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG signature"
    pos, chunks, idat = 8, [], b""
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + n]
        (crc,) = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])
        assert zlib.crc32(kind + body) & 0xFFFFFFFF == crc, f"bad CRC in chunk {kind!r}"
        chunks.append(kind)
        if kind == b"IDAT":
            idat += body
        if kind == b"IHDR":
            w, h, depth, colour = struct.unpack(">IIBB", body[:10])
        pos += 12 + n
    assert chunks[0] == b"IHDR" and chunks[-1] == b"IEND" and b"IDAT" in chunks
    channels = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}[colour]
    raw = zlib.decompress(idat)
    assert len(raw) == h * (1 + (w * channels * depth + 7) // 8)
    return w, h


def _decode_img(src):
    prefix = "data:image/png;base64,"
    assert src.startswith(prefix), src[:40]
    return base64.b64decode(src[len(prefix):], validate=True)


# ------------------------------------------------------------------------------ the page
def test_page_is_well_formed_with_every_section(page):
    p = _parse(page)
    assert page.startswith("<!DOCTYPE html>")
    assert not p.errors, p.errors[:5]
    assert not p.stack, f"unclosed tags: {p.stack}"
    assert p.sections == [k for k, _ in SECTIONS]  # all of them, in order (images too: a folder was given)
    ids = [v for _, k, v in p.attrs if k == "id"]
    assert len(ids) == len(set(ids)), "duplicate ids"
    for k, title in SECTIONS:
        assert f'href="#{k}"' in page and title in page


def test_every_image_is_an_embedded_valid_png(page):
    p = _parse(page)
    # coverage, residuals (all, per view), distortion, field uncertainty, per-view bars, truth field, correlation,
    # export, image
    assert len(p.imgs) == 10
    for a in p.imgs:
        data = _decode_img(a["src"])
        w, h = _png_info(data)
        assert (int(a["width"]), int(a["height"])) == (w, h)
        assert 100 <= w <= 1400 and 80 <= h <= 1400, (w, h)
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape[:2] == (h, w)
        assert img.std() > 5, "a blank figure"
        assert a.get("alt")


def test_no_external_resources(page):
    p = _parse(page)
    assert not {"script", "link", "iframe", "object", "embed", "video", "audio", "base", "form"} & set(p.tags)
    for tag, k, v in p.attrs:
        if k in ("src", "srcset", "poster", "data", "action", "background"):
            assert v.startswith("data:image/png;base64,"), (tag, k, v[:60])
        if k == "href":
            assert v.startswith("#"), (tag, v)
        assert not k.startswith("on"), f"event handler {k} on <{tag}>"
    style = "".join(p.styles)
    assert "url(" not in style and "@import" not in style
    without_data = re.sub(r'data:image/png;base64,[A-Za-z0-9+/=]+', "", page)
    assert not re.search(r"(https?:)?//[a-z0-9]", without_data, re.I), "an external address is in the page"


def test_page_reflows_on_a_narrow_screen(page):
    """Issue 11.6, readable at 400 px (static half; the browser half is below): the viewport meta,
    every table in a wrapper that scrolls sideways, images scaled to the width, no fixed width."""
    p = _parse(page)
    assert 'name="viewport" content="width=device-width' in page
    css = "".join(p.styles)
    assert re.search(r"\.tw\{[^}]*max-width:100%;overflow-x:auto", css)
    assert re.search(r"figure img\{[^}]*max-width:100%;height:auto", css)
    assert not re.search(r"(?<![-\w])width:\s*\d{3,}px", css), "a fixed width wider than a phone"
    assert page.count("<table") == page.count('<div class="tw"><table'), "a table outside its scroll wrapper"


def test_page_size(page):
    assert len(page.encode()) < 3_000_000


def test_numbers_come_from_evaluate_and_export(page, calib, sim):
    from lenscal.evaluation import evaluate
    from lenscal.export import convert_to_opencv
    m = evaluate(calib, sim.test, truth=sim, train=sim.train)
    text = " ".join(_parse(page).text)
    assert format(m["e_d"]["mean_px"], ".4g") in text
    assert format(m["straightness"]["rms_px"], ".4g") in text
    assert format(m["nce"]["mean"], ".3g") in text
    assert format(m["field"]["image"]["rms_px"], ".4g") in text
    conv = convert_to_opencv(calib)
    assert format(conv.rms_px, ".3g") in text and format(conv.max_px, ".3g") in text
    unc = calib.diagnostics.get("refine", {}).get("uncertainty") or calib.diagnostics["distortion_fit"]["uncertainty"]
    assert format(unc["condition_number"], ".3g") in text
    for name in calib.distortion.theta_names:
        assert f"<b>{name}</b>" in page
    for v in sim.train.names + sim.test.names:
        assert v in text
    assert "plumb_bob" in text and "rational_polynomial" in text
    assert "exaggerated" in text  # the residual arrows state their scale
    assert "distortion centre" in text and "image centre" in text


def test_field_uncertainty_section(page, calib):
    """The map with the boards' hull, the numbers of diagnostics.field_uncertainty, the summary tile,
    and plainly: noise only, not model error."""
    i = page.index('<section id="uncertainty">')
    sec = page[i:page.index("</section>", i)]
    assert "covers noise, not model error" in sec and "hull" in sec and "<img" in sec
    fu = calib.diagnostics["field_uncertainty"]
    assert f"{fu['rms_px']:.3g}&nbsp;px" in sec and f"{fu['board_rms_px']:.3g}&nbsp;px" in sec
    assert "field uncertainty (RMS, noise only)" in page


def test_field_uncertainty_section_without_a_covariance(calib, sim):
    bare = dataclasses.replace(calib, diagnostics={})
    html = make_report(bare, sim.train)
    i = html.index('<section id="uncertainty">')
    assert "No prediction of the field uncertainty" in html[i:html.index("</section>", i)]


def test_held_out_error_shown_or_how_to_get_it(page, calib, sim):
    import html
    from lenscal.evaluation import held_out_line
    text = html.unescape(re.sub(r"<[^>]+>", "", page))
    assert "carries no held-out error" in text and "lenscal calibrate IMAGES --output-dir DIR" in text
    h = {"kfold": 3, "seed": 0, "method": "hmldc", "views": 6, "mean_error_px": 0.123456, "nce": 0.5,
         "train_error_px": 0.1, "folds": [{"fold": k + 1, "test_views": [f"v{k}"], "mean_error_px": 0.12,
                                          "nce": 0.5, "train_error_px": 0.1} for k in range(3)]}
    with_h = dataclasses.replace(calib, camera_matrix=None, diagnostics={**calib.diagnostics, "held_out": h})
    text = html.unescape(make_report(with_h, sim.train))
    assert held_out_line(h) in text and "mean error 0.1235 px, NCE 0.500 (training 0.1000 px)" in text
    assert "carries no held-out error" not in text


def test_uncertainty_is_on_the_models_scale(calib):
    """hmldc stores its standard deviations on the model's own scale (``scale_px``); the report
    shows them as they are, and re-expresses older files that give only ``scale_during_fit``."""
    import copy
    from lenscal.report.analysis import _uncertainty
    src = calib.diagnostics.get("refine", {}).get("uncertainty") or calib.diagnostics["distortion_fit"]["uncertainty"]
    assert src["scale_px"] == pytest.approx(calib.distortion.scale[0])
    u = _uncertainty(calib)
    raw = dict(zip(src["names"], src["std"]))
    for name in ("k1", "k2", "p1", "u0"):
        assert u["std"][name] == pytest.approx(raw[name], rel=1e-12)
    assert u["corr"].shape == (len(raw), len(raw))
    old = copy.deepcopy(calib)  # an old-style file: std on the fit's scale, no scale_px
    old.diagnostics.pop("refine", None)
    fit = old.diagnostics["distortion_fit"]
    fit["uncertainty"].pop("scale_px")
    f = old.distortion.scale[0] / fit["scale_during_fit"]
    raw = dict(zip(fit["uncertainty"]["names"], fit["uncertainty"]["std"]))
    u = _uncertainty(old)
    assert u["std"]["k1"] == pytest.approx(raw["k1"] * f ** 2, rel=1e-12)
    assert u["std"]["k2"] == pytest.approx(raw["k2"] * f ** 4, rel=1e-12)
    assert u["std"]["p1"] == pytest.approx(raw["p1"] * f, rel=1e-12)


def test_views_too_small_for_a_pose_are_left_out_of_the_metrics(calib, sim):
    from lenscal.report.analysis import _metrics
    q = np.full_like(sim.train.views[0].corners, np.nan)
    q[:3] = sim.train.views[0].corners[:3]
    obs = Observations(sim.train.image_size, BOARD, [View("few", q)] + list(sim.train.views[1:]))
    m, notes = _metrics(calib, obs, None, obs)
    assert set(m["e_d"]["views"]) == set(sim.train.names[1:])
    assert len(notes) == 1 and "left out" in notes[0] and "few" in notes[0]


def test_model_without_K_and_images_that_cannot_be_shown(calib, sim, tmp_path):
    """No K: no e_d/NCE/exports, residuals through homographies; unreadable and wrong-size images
    are skipped with a note; no test, no truth."""
    bare = dataclasses.replace(calib, camera_matrix=None, poses={}, diagnostics={})
    (tmp_path / "broken.png").write_bytes(b"not a png")
    cv2.imwrite(str(tmp_path / "small.png"), np.full((60, 80), 128, np.uint8))
    html = make_report(bare, sim.train, images=tmp_path)
    p = _parse(html)
    assert not p.errors and not p.stack
    assert p.sections == [k for k, _ in SECTIONS]
    for a in p.imgs:
        _png_info(_decode_img(a["src"]))
    text = " ".join(p.text)
    assert "no camera matrix" in text
    assert "homography per view" in text
    assert "skipped broken.png" in text and "skipped small.png" in text
    assert "no uncertainty" in text



# ------------------------------------------------------------------------------ bad input
def _other(obs, *, image_size=None, board=None):
    return Observations(image_size or obs.image_size, board or obs.board,
                        [View(v.name, v.corners) for v in obs.views])


@pytest.mark.parametrize("case, words", [
    ("obs_size", ["`obs`", "800x600", "640x480"]),
    ("obs_board", ["`obs`", "board"]),
    ("test_size", ["`test`", "800x600"]),
    ("test_board", ["`test`", "board"]),
    ("truth_size", ["truth", "800x600"]),
    ("truth_views", ["not in the truth"]),
    ("images_missing", ["images folder", "does not exist"]),
    ("not_a_calibration", ["`calib`", "Calibration"]),
])
def test_bad_input_is_one_clear_line(case, words, calib, sim, tmp_path):
    other_board = Board(rows=9, cols=12, spacing=25.0, unit="mm")
    obs, kw, cal = sim.train, {}, calib
    if case == "obs_size":
        obs = _other(sim.train, image_size=(800, 600))
    elif case == "obs_board":
        obs = _other(sim.train, board=other_board)
    elif case == "test_size":
        kw["test"] = _other(sim.test, image_size=(800, 600))
    elif case == "test_board":
        kw["test"] = _other(sim.test, board=other_board)
    elif case == "truth_size":
        t = sim.truth_dict()
        t["image_size"] = [800, 600]
        kw["truth"] = t
    elif case == "truth_views":
        kw["truth"] = sim
        kw["test"] = Observations(sim.test.image_size, sim.test.board, [View("elsewhere", sim.test.views[0].corners)])
    elif case == "images_missing":
        kw["images"] = tmp_path / "nope"
    elif case == "not_a_calibration":
        cal = calib.to_dict()
    with pytest.raises(InputError) as e:
        make_report(cal, obs, **kw)
    msg = str(e.value)
    assert "\n" not in msg and len(msg) < 300
    for w in words:
        assert w in msg, (w, msg)


# ------------------------------------------------------------------------------ output
def test_write_report_is_atomic(calib, sim, tmp_path, monkeypatch):
    import lenscal.report.page as report
    out = tmp_path / "report.html"
    out.write_text("old")
    with pytest.raises(InputError):
        write_report(calib, _other(sim.train, image_size=(800, 600)), out)
    assert out.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.html"]

    calls = []
    real = report.write_atomic

    def spy(path, data):
        calls.append(Path(path))
        real(path, data)

    monkeypatch.setattr(report, "make_report", lambda *a, **k: "<!DOCTYPE html>\n<p>page</p>\n")
    monkeypatch.setattr(report, "write_atomic", spy)
    assert write_report(calib, sim.train, out) == out
    assert calls == [out] and out.read_text() == "<!DOCTYPE html>\n<p>page</p>\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.html"]  # no temporary file left
    with pytest.raises(InputError, match="does not exist"):
        write_report(calib, sim.train, tmp_path / "missing" / "r.html")


# ------------------------------------------------------------------------------ CLI
@pytest.fixture(scope="module")
def files(sim, calib, tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    paths = save_simulation(sim, d)
    save_model(calib, d / "model.json")
    paths["model"] = d / "model.json"
    return paths


def test_cli_command(files, tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="lenscal")
    register_cli(parser.add_subparsers(dest="command"))
    out = tmp_path / "r.html"
    args = parser.parse_args(["report", "--model", str(files["model"]), "--observations", str(files["train"]),
                              "--test", str(files["test"]), "--truth", str(files["truth"]), "--output", str(out)])
    assert args.run(args) == 0
    html = out.read_text()
    p = _parse(html)
    assert not p.errors and p.sections == [k for k, _ in SECTIONS if k != "images"]
    assert str(files["model"]) in html  # the sources are listed
    assert "wrote" in capsys.readouterr().err


def test_cli_bad_input_through_main(files, tmp_path, capsys, monkeypatch):
    from lenscal import cli
    obs = Observations((800, 600), BOARD, [View("v", np.full((BOARD.size, 2), 5.0))])
    bad = tmp_path / "bad.json"
    save_observations(obs, bad)
    out = tmp_path / "r.html"
    code = cli.main(["report", "--model", str(files["model"]), "--observations", str(bad), "--output", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and not out.exists()
    assert err.count("\n") == 1 and err.startswith("lenscal: error:") and "800x600" in err
    assert cli.main(["report", "--model", str(files["model"]), "--output", str(out)]) == 2  # missing option
    assert "--observations" in capsys.readouterr().err


def test_cli_skips_empty_views_when_asked(files, tmp_path, capsys):
    """A corner file with a view that found no corner (as real detections have): refused with the
    flag named, read with ``--skip-empty-views`` (as ``calibrate`` reads it)."""
    import json
    from lenscal import cli
    d = json.loads(Path(files["train"]).read_text())
    d["views"].append({"name": "blank", "corners": [None] * len(d["views"][0]["corners"])})
    obs = tmp_path / "with_blank.json"
    obs.write_text(json.dumps(d))
    out = tmp_path / "r.html"
    base = ["report", "--model", str(files["model"]), "--observations", str(obs), "--output", str(out)]
    assert cli.main(base) == 2 and not out.exists()
    assert "--skip-empty-views" in capsys.readouterr().err
    assert cli.main(base + ["--skip-empty-views", "--no-progress"]) == 0 and out.exists()


# ------------------------------------------------------------------------------ real browser
_CHECK_SCRIPT = """<script>
window.addEventListener("load", function () {
  var imgs = document.images, bad = [], sizes = [];
  for (var i = 0; i < imgs.length; i++) {
    var im = imgs[i], r = im.getBoundingClientRect();
    if (!(im.complete && im.naturalWidth > 0 && im.naturalHeight > 0 && r.width > 0 && r.height > 0)) bad.push(i);
    sizes.push(im.naturalWidth + "x" + im.naturalHeight);
  }
  var d = document.createElement("pre");
  d.textContent = "LENSCAL-CHECK images=" + imgs.length + " broken=" + bad.join(",") + " sizes=" +
                  sizes.join(",") + " sections=" + document.querySelectorAll("section").length + " END";
  document.body.appendChild(d);
});
</script>"""


def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    return "/usr/bin/chromium" if os.access("/usr/bin/chromium", os.X_OK) else None


def _run_chromium(exe, profile, *args):
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--disable-dev-shm-usage", "--hide-scrollbars", "--mute-audio", f"--user-data-dir={profile}", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, f"chromium failed ({r.returncode}): {r.stderr[-2000:]}"
    return r.stdout


_NARROW_SCRIPT = """<script>
function check() {
  var f = document.getElementById("f"), d = f.contentDocument, win = f.contentWindow;
  var W = d.documentElement.clientWidth, bad = [], all = d.querySelectorAll("body *");
  for (var i = 0; i < all.length; i++) {
    var r = all[i].getBoundingClientRect(), p = all[i].parentElement, inside = false;
    if (!(r.width > 0 && r.right > W + 2)) continue;
    for (; p && p !== d.body; p = p.parentElement) {
      var o = win.getComputedStyle(p).overflowX;
      if (o == "auto" || o == "scroll") { inside = true; break; }
    }
    if (!inside) bad.push(all[i].tagName + "." + all[i].className);
  }
  var out = document.createElement("pre");
  out.textContent = "LENSCAL-NARROW width=" + W + " scroll=" + d.documentElement.scrollWidth + " bad=" +
                    bad.slice(0, 10).join(",") + " END";
  document.body.appendChild(out);
}
</script>"""


def test_page_fits_400px_in_chromium(page, tmp_path):
    """At 400 px nothing sticks out sideways except inside the tables' scroll wrappers. Headless
    Chromium keeps its window at least 500 px wide, so the page is shown in a 400 px iframe."""
    import html
    exe = _chromium()
    if exe is None:
        pytest.skip("no chromium binary found (Debian: apt-get install chromium)")
    harness = tmp_path / "narrow.html"
    harness.write_text(f'<!DOCTYPE html><html><head><meta charset="utf-8">{_NARROW_SCRIPT}</head>'
                       '<body style="margin:0">'
                       f'<iframe id="f" style="width:400px;height:1500px;border:0" onload="check()" '
                       f'srcdoc="{html.escape(page, quote=True)}"></iframe></body></html>', encoding="utf-8")
    dom = _run_chromium(exe, tmp_path / "profile", "--window-size=800,1500", "--dump-dom", harness.as_uri())
    m = re.search(r"LENSCAL-NARROW width=(\d+) scroll=(\d+) bad=([^ ]*) END", dom)
    assert m, f"the check script did not run; DOM ends: {dom[-300:]!r}"
    assert int(m.group(1)) == 400 and int(m.group(2)) <= 402 and m.group(3) == "", m.group(0)


def test_page_renders_in_chromium(page, tmp_path):
    exe = _chromium()
    if exe is None:
        pytest.skip("no chromium binary found (Debian: apt-get install chromium)")
    p = _parse(page)
    checked = tmp_path / "checked.html"
    checked.write_text(page.replace("</body>", _CHECK_SCRIPT + "</body>"), encoding="utf-8")
    dom = _run_chromium(exe, tmp_path / "profile", "--dump-dom", checked.as_uri())
    m = re.search(r"LENSCAL-CHECK images=(\d+) broken=([\d,]*) sizes=([\dx,]*) sections=(\d+) END", dom)
    assert m, f"the check script did not run; DOM starts: {dom[:300]!r}"
    assert int(m.group(1)) == len(p.imgs) and m.group(2) == "", f"images not loaded: {m.group(2)}"
    assert m.group(3).split(",") == [f'{a["width"]}x{a["height"]}' for a in p.imgs]
    assert int(m.group(4)) == len(SECTIONS)

    plain = tmp_path / "report.html"
    plain.write_text(page, encoding="utf-8")
    shot = tmp_path / "screenshot.png"
    _run_chromium(exe, tmp_path / "profile", f"--screenshot={shot}", "--window-size=1280,3000", plain.as_uri())
    img = cv2.imread(str(shot), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[:2] == (3000, 1280)
    assert img.std() > 20, "blank screenshot"
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    assert (hsv[..., 1] > 80).mean() > 0.01, "no coloured figure in the screenshot"
    keep = os.environ.get("LENSCAL_REPORT_SCREENSHOT")
    if keep:
        shutil.copyfile(shot, keep)


def test_model_section_shows_the_model_spread(page, calib):
    import html
    spread = calib.diagnostics["model_selection"]["spread"]
    text = html.unescape(page)
    if spread["members"]:
        assert "tied model" in text and all(m["model"] in text for m in spread["members"])
        assert 'alt="model spread"' in page  # the map of the farthest member
    else:
        assert "no other model fitted in full predicts held-out views" in text


def test_a_model_whose_field_of_view_ends_inside_the_image_is_shown_so_not_as_a_fold():
    """A lens with rays beyond 90 degrees in the image's corners (tests/test_one_to_one.py): the
    distortion section counts the pixels with no ray, greys them in the figure and keeps its colour
    scale to the 95th percentile; it does not call them a fold; the calibration's field-of-view
    warning is on the page."""
    import html
    import warnings

    from lenscal.models import FisheyeModel
    truth = FisheyeModel([2.0, -0.02, 0.0], centre=(320.0, 240.0), scale=400.0, radial=2)
    sim = simulate("hard", 0.1, rng=0, distortion=truth, focal=200.0, n_train=8, n_test=0)
    calib = hmldc(sim.train)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no raw numpy warning (e.g. all image corners without a ray)
        text = html.unescape(make_report(calib, sim.train))
    assert re.search(r"grid pixels with no ray \(beyond the model's field of view; grey in the figure\)"
                     r"</td><td>[1-9]\d* of \d+", text)
    assert "the model cannot be inverted at" not in text and "fold of the" not in text
    assert "the model has no ray for" in text
    assert "The colour scale stops at" in text and "the 95th percentile" in text
    # a model file without the calibration's warning (another method, an older file): the page says it
    bare = dataclasses.replace(calib, diagnostics={k: v for k, v in calib.diagnostics.items() if k != "warnings"})
    text = html.unescape(make_report(bare, sim.train))
    assert re.search(r"the model has no ray for [1-9][\d.]*% of the image, in the border of the image", text)
