"""Shared fixtures. Real data lives in ../shared/data beside the repository; tests that need it
skip cleanly when it is absent."""
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared"
DATA = SHARED / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not DATA.is_dir():
        pytest.skip("../shared/data is not present")
    return DATA


@pytest.fixture(scope="session")
def sim_hard():
    from lenscal.evaluation.synthetic import simulate
    return simulate("hard", 0.1, rng=0)


@pytest.fixture(scope="session")
def sim_hard_clean():
    from lenscal.evaluation.synthetic import simulate
    return simulate("hard", 0.0, rng=1)
