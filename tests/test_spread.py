"""The model spread: how far from the chosen model the models tied with it put the same ray in the
image, and the warnings that the data do not decide the distortion beyond the boards."""
import numpy as np
import pytest

import lenscal
from lenscal.cli.common import selection_lines
from lenscal.evaluation.field import field_error
from lenscal.methods.spread import SPREAD_WARN_PX, model_spread, ray_distances, spread_line, spread_warning
from lenscal.estimation.pinhole import apply_homography, fit_homography
from lenscal.models import make_model, model_from_dict
from lenscal.uncertainty import GRID, image_grid

SIZE = (640, 480)


def _poly(k1, k2=0.0, centre=(320.0, 240.0)):
    return make_model("polynomial", centre=centre, scale=400.0, coeffs=[k1, k2], radial=2, tangential=False)


def _centre_corners():
    u, v = np.meshgrid(np.linspace(200, 440, 9), np.linspace(150, 330, 7))
    return np.column_stack([u.ravel(), v.ravel()])


def test_identical_models_do_not_spread_and_a_different_one_does_by_its_rays_in_the_image():
    a = _poly(-0.2)
    same = model_spread(a, {"copy": _poly(-0.2)}, SIZE, corners=_centre_corners())
    assert same["rms_px"] < 1e-9 and same["board_max_px"] < 1e-9
    other = _poly(-0.2, 0.05)
    s = model_spread(a, {"copy": _poly(-0.2), "k2": other}, SIZE, corners=_centre_corners())
    assert s["farthest"] == "k2" and [m["model"] for m in s["members"]] == ["copy", "k2"] and s["failed"] == 0
    # by hand: the chosen model's ideal points mapped onto the other's by their best homography,
    # then distorted by the other; the distance to the pixel in the captured image
    q = image_grid(SIZE, *GRID)
    A = fit_homography(a.undistort(q), other.undistort(q))
    d = np.hypot(*(other.distort(apply_homography(A, a.undistort(q))) - q).T)
    assert s["rms_px"] == pytest.approx(np.sqrt(np.mean(d ** 2)), rel=1e-6)
    assert s["max_px"] == pytest.approx(d.max(), rel=1e-6)
    # a weak lens: its image and ideal pixels nearly coincide, so the field error measures about the same
    weak, weak2 = _poly(-0.01), _poly(-0.01, 0.01)
    w = model_spread(weak, {"k2": weak2}, SIZE)
    assert w["rms_px"] == pytest.approx(field_error(weak2, weak, SIZE)["rms"], rel=0.05)
    # the difference is a k2 r^4 term: small inside the central boards, largest at the image corners
    assert 0 < s["board_rms_px"] < 0.2 * s["rms_px"] and s["max_px"] > s["rms_px"]


class _NoRayBeyond:
    """A model whose distortion cannot place rays right of u = 600 px (as a rational model's pole)."""

    def __init__(self, model):
        self.model = model

    def undistort(self, q):
        return self.model.undistort(q)

    def distort(self, q, q0=None):
        out = self.model.distort(q, q0=q0)
        out[q[:, 0] > 600] = np.nan
        return out

    def to_dict(self):
        return self.model.to_dict()


def test_a_ray_one_model_cannot_place_is_counted_not_hidden():
    a = _poly(-0.2)
    s = model_spread(a, {"pole": _NoRayBeyond(_poly(-0.2, 0.05))}, SIZE)
    assert 0 < s["failed"] < 825 and "left out" in spread_line(s)


def test_no_tied_member_is_said_not_hidden():
    s = model_spread(_poly(-0.2), {}, SIZE)
    assert s["members"] == [] and s["rms_px"] is None and spread_warning(s) is None
    assert "no other model fitted in full" in spread_line(s)
    assert spread_line(None) is None and spread_warning(None) is None


def test_the_warning_fires_on_the_rms_over_the_image_and_names_the_farthest_member():
    def spread(rms, board_max=0.2):
        return {"farthest": "fisheye radial=4", "rms_px": rms, "max_px": 8 * rms, "board_rms_px": 0.05,
                "board_max_px": board_max, "members": [{"model": "fisheye radial=4"}]}
    assert spread_warning(spread(0.9 * SPREAD_WARN_PX)) is None
    w = spread_warning(spread(3.0))
    assert "fisheye radial=4" in w and "24.0 px" in w and "3.00 px" in w and "extrapolation" in w
    assert "extrapolation" not in spread_warning(spread(3.0, board_max=2.0))  # they part inside the boards too
    line = spread_line(spread(3.0))
    assert "1 other model" in line and "fisheye radial=4" in line
    assert any("model spread" in s for s in selection_lines({"criterion": "c", "candidates": [],
                                                            "spread": spread(3.0)}))


def test_the_default_calibration_reports_the_spread_of_its_fitted_tied_members():
    obs = lenscal.simulate("soft", 1.0, rng=2).train
    calib = lenscal.calibrate(obs)
    sel = calib.diagnostics["model_selection"]
    fitted = {r["model"]: r for r in sel["candidates"] if r["fitted"] and r.get("one_to_one")}
    spread = sel["spread"]
    if len(fitted) < 2:
        assert spread["members"] == []
        return
    for m in spread["members"]:
        assert m["model"] in fitted and not fitted[m["model"]]["chosen"]
        assert model_from_dict(m["distortion"]).name == fitted[m["model"]]["family"]
        assert m["board_rms_px"] < m["rms_px"]  # the boards decide the distortion better than the corners
    warned = any("predicts held-out views as well" in w for w in calib.diagnostics.get("warnings", []))
    assert warned == (spread["rms_px"] > SPREAD_WARN_PX)
    # the report's map: the farthest member gauged inside the boards' hull, so there they agree
    pytest.importorskip("matplotlib")
    from lenscal.report.figures import _spread_map_html
    from lenscal.uncertainty import convex_hull, hull_pixels
    assert 'alt="model spread"' in _spread_map_html(calib.distortion, obs.image_size, obs, spread)
    far = next(m for m in spread["members"] if m["model"] == spread["farthest"])
    chosen = getattr(calib.distortion, "base_model", calib.distortion)  # the parametric choice under a field
    region = hull_pixels(obs.image_size, convex_hull(obs.corners().reshape(-1, 2)), GRID)
    d = ray_distances(chosen, model_from_dict(far["distortion"]), image_grid(obs.image_size, *GRID), gauge=region)
    inside = ray_distances(chosen, model_from_dict(far["distortion"]), region)
    assert np.nanmax(inside) == pytest.approx(far["board_max_px"], rel=1e-6)  # the table's hull numbers
    assert np.nanmax(d) > far["max_px"]  # gauged on the hull, the image corners part further


def test_a_circular_fisheye_seen_only_near_its_centre_is_warned_about(shared_data):
    """fisheye-stereo-left: the boards reach 47 % of the half-diagonal; beyond them neither the noise
    nor the choice among tied models decides where a ray lands (both warnings); the hull is decided."""
    obs = lenscal.load_observations(shared_data / "fisheye-stereo-left" / "corners.opencv.json")
    calib = lenscal.calibrate(obs)
    fu = calib.diagnostics["field_uncertainty"]
    spread = calib.diagnostics["model_selection"]["spread"]
    assert fu["captured_rms_px"] > 10 * SPREAD_WARN_PX and fu["board_rms_px"] < 0.5
    warnings = calib.diagnostics.get("warnings", [])
    assert any("by the noise alone" in w for w in warnings)
    if spread["members"]:
        assert spread["board_rms_px"] < 0.5 < spread["rms_px"]
        assert (spread["rms_px"] > SPREAD_WARN_PX) == any("predicts held-out views as well" in w for w in warnings)
