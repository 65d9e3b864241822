from __future__ import annotations

import numpy as np
import pytest

from cdpr_hil.config import RigConfig


@pytest.fixture(scope="session")
def cfg() -> RigConfig:
    """The paper's rig."""
    return RigConfig()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def poses(rng: np.random.Generator) -> np.ndarray:
    """20 random poses well inside the paper's frame (below the winches, inside their footprint)."""
    count = 20
    return np.column_stack(
        [rng.uniform(-0.35, 0.35, count), rng.uniform(-0.35, 0.35, count), rng.uniform(-0.9, -0.15, count)]
    )


@pytest.fixture(scope="session", autouse=True)
def compiled_solver_cache(tmp_path_factory: pytest.TempPathFactory):
    """Every test (and every subprocess it starts) shares one cache of compiled solver code per run, so
    each controller is compiled once per test run and never into the user's own cache."""
    import os

    previous = os.environ.get("CDPR_HIL_CACHE")
    path = tmp_path_factory.mktemp("cdpr-hil-cache")
    os.environ["CDPR_HIL_CACHE"] = str(path)
    yield path
    if previous is None:
        os.environ.pop("CDPR_HIL_CACHE", None)
    else:
        os.environ["CDPR_HIL_CACHE"] = previous


@pytest.fixture(scope="module")
def module_solver_cache(tmp_path_factory: pytest.TempPathFactory):
    """A module's own cache of compiled solver code instead of the run's (one compile per module): for the
    RTI modules, which corrupt cache entries on purpose and compare backends built from the same code."""
    path = tmp_path_factory.mktemp("cdpr-hil-cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("CDPR_HIL_CACHE", str(path))
    yield path
    mp.undo()
