"""Image coverage: regions lacking corners, the reach towards the image corners, the border cells."""
import numpy as np

from lenscal.board import Board
from lenscal.evaluation import coverage_advice, image_coverage
from lenscal.evaluation.coverage import REGION_NAMES, coverage_cells
from lenscal.observations import Observations, View


def grid_view(name, u0, u1, v0, v1, board):
    u, v = np.meshgrid(np.linspace(u0, u1, board.cols), np.linspace(v0, v1, board.rows))
    return View(name, np.column_stack([u.ravel(), v.ravel()]))


def test_full_coverage_and_reach():
    b = Board(rows=30, cols=40)
    obs = Observations((640, 480), b, [grid_view("a", 0, 639, 0, 479, b)])
    cov = image_coverage(obs)
    assert cov["lacking"] == [] and cov["filled_fraction"] == 1.0
    assert cov["outer_band"]["filled_fraction"] == 1.0
    assert all(d < 1e-9 for d in cov["reach_px"].values())
    assert "every region" in coverage_advice(cov)
    assert coverage_cells((640, 480)) == (16, 12)


def test_lacking_regions_named_emptiest_first():
    b = Board(rows=20, cols=20)
    # corners over the left two thirds and the top half of the right third
    views = [grid_view("a", 0, 420, 0, 479, b), grid_view("b", 430, 639, 0, 200, b)]
    obs = Observations((640, 480), b, views)
    cov = image_coverage(obs)
    assert cov["lacking"][0] == "bottom-right"
    assert "right" not in cov["lacking"] or cov["regions"]["right"] < 0.5
    assert "top-right" not in cov["lacking"] and "centre" not in cov["lacking"]
    assert cov["reach_px"]["bottom-right"] > 200
    line = coverage_advice(cov)
    assert line.startswith("coverage: regions lacking corners") and "bottom-right 0%" in line
    assert set(cov["regions"]) == {n for row in REGION_NAMES for n in row}


def test_missing_corners_and_extra_views():
    b = Board(rows=10, cols=10)
    v = grid_view("a", 0, 300, 0, 200, b)
    c = np.array(v.corners)
    c[:80] = np.nan  # rows 0-7 (v < 170 px) undetected
    obs = Observations((640, 480), b, [View("a", c)])
    cov = image_coverage(obs)
    assert "top-left" in cov["lacking"]
    extra = Observations((640, 480), b, [grid_view("t", 0, 639, 0, 479, b)])
    assert "top-left" not in image_coverage(obs, extra)["lacking"]
