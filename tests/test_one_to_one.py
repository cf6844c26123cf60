"""The one-to-one guarantee (``lenscal.models.one_to_one``): folds, the field of view, an inexact
inverse and observed corners beyond the model's reach, each against an independent count on a
dense pixel grid; and the field-of-view warning of a calibration whose model ends inside the image."""
import numpy as np
import pytest

import lenscal
from lenscal.models import FisheyeModel, make_model
from lenscal.models.one_to_one import check_one_to_one, field_of_view_warning, image_region

from test_models import CONFIGS, realistic

SIZE = (640, 480)


def dense_grid(size=SIZE, step=1.0):
    w, h = size
    u, v = np.meshgrid(np.arange(0.0, w, step), np.arange(0.0, h, step))
    return u.ravel(), v.ravel()


@pytest.mark.parametrize("name, config", [(n, c) for n in ("polynomial", "rational", "fisheye", "opencv")
                                          for c in CONFIGS[n][:3]])
def test_realistic_models_are_one_to_one_over_the_whole_image(name, config):
    one = check_one_to_one(realistic(name, config), SIZE)
    assert one.ok and one.reason is None and one.region is None
    assert one.outside_fraction == 0 and one.fold_fraction == 0 and one.outside_region is None
    assert one.max_roundtrip_px < 1e-6
    assert field_of_view_warning(one) is None


def test_a_fold_is_found_and_named_where_it_is():
    # undistortion x (1 - k1 r^2) (the paper's sign): its Jacobian determinant (1 - k1 r^2)(1 - 3 k1 r^2)
    # changes sign at r = sqrt(1 / (3 k1)) = 0.913 of the scale (365 px): the image's corners fold
    centre, scale, k1 = np.array([320.0, 240.0]), 400.0, 0.4
    model = make_model("polynomial", centre=centre, scale=scale, coeffs=[k1], radial=1, tangential=False)
    one = check_one_to_one(model, SIZE)
    u, v = dense_grid()
    r2 = ((u - centre[0]) ** 2 + (v - centre[1]) ** 2) / scale ** 2
    expected = np.mean(1 - 3 * k1 * r2 <= 0)
    assert 0.005 < expected < 0.05
    assert not one.ok and one.fold_fraction == pytest.approx(expected, abs=0.005)
    assert "folds" in one.reason
    assert one.region.startswith("the top-left corner, top-right corner, bottom-left corner and bottom-right corner")
    assert one.reason.endswith(one.region)


def test_the_field_of_view_ending_inside_the_image_is_measured_not_an_error():
    # a fisheye whose rays reach 90 degrees (m theta(r) = pi / 2) inside the image's corners
    c, S, m, k1 = np.array([320.0, 240.0]), 400.0, 2.0, -0.02
    model = FisheyeModel([m, k1, 0.0], centre=c, scale=S, radial=2)
    one = check_one_to_one(model, SIZE)
    u, v = dense_grid()
    r = np.hypot(u - c[0], v - c[1]) / S
    angle = m * r * (1 + k1 * r * r)
    # beyond 90 degrees, or an ideal point beyond 5 image diagonals of the image's centre (a ray
    # within a few degrees of 90: no undistorted image holds it)
    with np.errstate(invalid="ignore"):
        ideal_r = np.where(angle < np.pi / 2, S * np.tan(np.minimum(angle, np.pi / 2 - 1e-12)) / m, np.inf)
    expected = np.mean(ideal_r > 5 * np.hypot(*SIZE))
    assert 0.05 < expected < 0.3
    assert one.ok and one.reason is None  # beyond 90 degrees is no ray, not a fold
    assert one.outside_fraction == pytest.approx(expected, abs=0.005)
    assert one.outside_region.startswith("the border of the image, all around")
    w = field_of_view_warning(one)
    assert f"{100 * one.outside_fraction:.3g}% of the image" in w and one.outside_region in w
    # an observed corner out there is a failure, named where it is
    corner = np.array([[5.0, 5.0], [320.0, 240.0]])
    bad = check_one_to_one(model, SIZE, observed=corner)
    assert not bad.ok and "1 observed corners lie beyond the model's field of view" in bad.reason
    assert "top-left corner" in bad.region


class _OffInverse:
    """A model whose distort direction misses by ``off`` px (the undistortion is the model's)."""

    def __init__(self, model, off):
        self.model, self.off = model, off
        self.closed_form = model.closed_form

    def forward_xy(self, *a, **kw):
        return self.model.forward_xy(*a, **kw)

    def distort(self, q):
        return self.model.distort(q) + self.off


def test_an_inexact_distort_direction_is_found():
    base = realistic("polynomial", CONFIGS["polynomial"][0])
    assert check_one_to_one(_OffInverse(base, 0.0), SIZE).ok
    one = check_one_to_one(_OffInverse(base, 1e-4), SIZE)
    assert not one.ok and "not exact" in one.reason and one.max_roundtrip_px == pytest.approx(np.hypot(1e-4, 1e-4))
    assert one.region.startswith("most of the image")


def test_image_region_names():
    assert image_region(np.array([1.0, 5.0]), np.array([2.0, 9.0]), SIZE).startswith("the top-left corner (u 1-5 px")
    assert image_region(np.array([630.0]), np.array([240.0]), SIZE).startswith("the right edge")
    u, v = dense_grid(step=40.0)
    edge = (u < 100) | (u > 540) | (v < 100) | (v > 380)
    assert image_region(u[edge], v[edge], SIZE).startswith("the border of the image, all around")


def test_a_calibration_whose_field_of_view_ends_inside_the_image_says_so():
    """A simulated lens with rays beyond 90 degrees in the image's corners (15 % of the image, as a
    circular fisheye's dark border): the fitted model's field of view ends where the lens's does,
    and the calibration warns with its share of the image; a narrow lens gets no such warning."""
    truth = FisheyeModel([2.0, -0.02, 0.0], centre=(320.0, 240.0), scale=400.0, radial=2)
    expected = check_one_to_one(truth, SIZE).outside_fraction
    sim = lenscal.simulate("hard", 0.1, rng=0, distortion=truth, focal=200.0)
    calib = lenscal.calibrate(sim.train)
    got = calib.diagnostics["one_to_one"]["outside_fraction"]
    assert got == pytest.approx(expected, abs=0.01)
    fov = [w for w in calib.diagnostics["warnings"] if w.startswith("the model has no ray for")]
    assert len(fov) == 1 and "the border of the image, all around" in fov[0]
    narrow = lenscal.calibrate(lenscal.simulate("hard", 0.1, rng=0).train)
    assert not any(w.startswith("the model has no ray") for w in narrow.diagnostics.get("warnings", []))
