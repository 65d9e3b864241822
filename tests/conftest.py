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
