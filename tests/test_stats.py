"""The loop's bounded statistics: histogram percentiles against numpy's, and fixed memory."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

from cdpr_hil.stats import HISTOGRAM_RESOLUTION, LogHistogram


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_percentiles_are_within_the_bin_resolution_of_the_exact_ones(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # Durations as a loop sees them: a mode near 2 ms, a long tail, some exact zeros (jitter).
    values = np.concatenate(
        [rng.lognormal(np.log(2e-3), 0.4, 5000), rng.exponential(8e-3, 100), np.zeros(20)]
    )
    h = LogHistogram()
    for v in values:
        h.add(float(v))
    assert h.count == values.size
    assert h.max == values.max()
    for q in (50, 90, 99, 99.9):
        exact = float(np.percentile(values, q, method="inverted_cdf"))
        assert h.percentile(q) == pytest.approx(exact, rel=HISTOGRAM_RESOLUTION)
    s = h.summary_ms()
    assert s["max"] == pytest.approx(values.max() * 1e3)
    assert s["p50"] == pytest.approx(np.percentile(values, 50, method="inverted_cdf") * 1e3, rel=2e-3)


def test_empty_nan_and_out_of_range_values() -> None:
    h = LogHistogram()
    assert math.isnan(h.percentile(50)) and math.isnan(h.summary_ms()["max"])
    h.add(float("nan"))
    h.add(float("inf"))
    assert h.count == 0  # not counted: a NaN latency (no feedback) is not a sample
    h.add(1e-9)  # below the first edge: counted in the first bin
    h.add(500.0)  # above the last: counted in the last, the maximum exact
    assert h.count == 2
    assert h.percentile(50) < 1e-6
    assert h.max == 500.0 and h.percentile(100) <= 500.0


def test_memory_does_not_grow_with_samples() -> None:
    h = LogHistogram()
    size = h.counts.nbytes + sys.getsizeof(h)
    for v in np.linspace(1e-4, 1e-1, 100_000):
        h.add(float(v))
    assert h.counts.nbytes + sys.getsizeof(h) == size
    assert h.counts.sum() == 100_000


def test_bad_ranges_are_refused() -> None:
    with pytest.raises(ValueError):
        LogHistogram(lo_s=1.0, hi_s=0.5)
    with pytest.raises(ValueError):
        LogHistogram(resolution=0.0)
