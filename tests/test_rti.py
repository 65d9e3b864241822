"""The real-time backend against the IPOPT reference (issue 3, in progress: see the README)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cdpr_hil import codegen
from cdpr_hil.closed_loop import simulate
from cdpr_hil.config import RigConfig
from cdpr_hil.goals import FigureEight
from cdpr_hil.ocp import Ocp, OcpSpec
from cdpr_hil.rti import stage_functions


@pytest.fixture(scope="session")
def solver_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One compile per test run: every RTI test shares this cache directory."""
    path = tmp_path_factory.mktemp("cdpr-hil-cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("CDPR_HIL_CACHE", str(path))
    yield path
    mp.undo()


def test_rti_matches_ipopt_closed_loop_cost_on_no_jerk(cfg: RigConfig, solver_cache: Path) -> None:
    # Hard height bound: the 1e6 exact-penalty weight of the default makes HPIPM's IPM crawl (README).
    spec = OcpSpec.aerial("no-jerk").with_(z_slack_weight=None)
    ref = simulate(cfg, spec, FigureEight(), 0.3, solver="ipopt")
    fast = simulate(cfg, spec, FigureEight(), 0.3, solver="rti")
    assert fast.summary["solver_failures"] == 0
    assert fast.summary["closed_loop_cost"] == pytest.approx(ref.summary["closed_loop_cost"], rel=5e-3)
    assert fast.summary["torque_nm"]["max"] <= cfg.limits.torque_max_nm
    assert fast.summary["max_abs_torque_rate_nmps"] <= cfg.limits.torque_rate_max_nmps * (1 + 1e-9)


def test_cache_is_reused_invalidated_by_a_rig_change_and_rebuilt_when_corrupt(
    cfg: RigConfig, solver_cache: Path
) -> None:
    stage, _ = stage_functions(Ocp(cfg, OcpSpec.aerial("no-jerk", horizon=10)))
    messages: list[str] = []
    codegen.compiled(stage, messages.append)
    entry, key, _ = codegen.entry_for(stage)
    built = (entry / "manifest.json").stat().st_mtime_ns
    messages.clear()
    codegen.compiled(stage, messages.append)
    assert messages == [] and (entry / "manifest.json").stat().st_mtime_ns == built  # reused

    heavier = RigConfig(rig=type(cfg.rig)(mass_kg=3.0))
    other, _ = stage_functions(Ocp(heavier, OcpSpec.aerial("no-jerk", horizon=10)))
    assert codegen.entry_for(other)[1] != key  # a rig change is a new entry

    lib = entry / json.loads((entry / "manifest.json").read_text())["library"]
    lib.write_bytes(lib.read_bytes()[:100])  # truncated: must be rebuilt, never loaded
    messages.clear()
    fn = codegen.compiled(stage, messages.append)
    assert any("compiling" in m for m in messages)
    assert fn.name() == stage.name()
