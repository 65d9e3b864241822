"""The compiled Riccati IPM (cdpr_hil.riccati) against HPIPM on the same QPs, in the RTI, and in closed loop
against IPOPT. Nothing here is timed (``cdpr-hil bench --variant base={} --variant
'ric={"qp_solver": "riccati"}'`` compares them)."""

from __future__ import annotations

import numpy as np
import pytest

from cdpr_hil.closed_loop import hover_start, simulate
from cdpr_hil.config import RigConfig
from cdpr_hil.goals import Circle, FigureEight
from cdpr_hil.hpipm import OcpQpDims, OcpQpSolver
from cdpr_hil.nmpc import NmpcController
from cdpr_hil.ocp import Ocp, OcpSpec
from cdpr_hil.riccati import RiccatiQpSolver
from cdpr_hil.rti import RtiBackend

N, NX, NU, NBX, NG = 6, 10, 4, 5, 3
IDXBX = np.array([2, 6, 7, 8, 9])  # the RTI's: height, then the four torques
TIGHT = {"tol_stat": 1e-10, "tol_eq": 1e-10, "tol_ineq": 1e-10, "tol_comp": 1e-10}


def random_qp(solver: OcpQpSolver | RiccatiQpSolver, ng: int, soft: bool, seed: int) -> None:
    """A random QP of the RTI's structure, with active input boxes, a one-sided height box and, with ``ng``,
    general rows; soft height and general rows with ``soft``."""
    rng = np.random.default_rng(seed)
    for k in range(N):
        if k > 0:
            solver.set("A", k, np.eye(NX) + 0.1 * rng.standard_normal((NX, NX)))
        solver.set("B", k, 0.1 * rng.standard_normal((NX, NU)))
        solver.set("b", k, 0.1 * rng.standard_normal(NX))
    for k in range(N + 1):
        m = rng.standard_normal((NX + NU, NX + NU))
        h = m @ m.T / (NX + NU) + 0.1 * np.eye(NX + NU)
        if k < N:
            solver.set("R", k, h[:NU, :NU])
            solver.set("r", k, rng.standard_normal(NU))
        if k > 0:
            solver.set("Q", k, h[NU:, NU:])
            solver.set("q", k, rng.standard_normal(NX))
            if k < N:
                solver.set("S", k, h[:NU, NU:])
    solver.set("idxbu", range(N), np.arange(NU))
    solver.set("lbu", range(N), np.full(NU, -0.5))
    solver.set("ubu", range(N), np.full(NU, 0.5))
    solver.set("idxbx", range(1, N + 1), IDXBX)
    solver.set("lbx", range(1, N + 1), np.full(NBX, -0.3))
    solver.set("ubx", range(1, N + 1), np.r_[0.2, np.full(NBX - 1, np.inf)])
    if ng:
        for k in range(N):
            if k > 0:
                solver.set("C", k, 0.3 * rng.standard_normal((ng, NX)))
            solver.set("D", k, 0.3 * rng.standard_normal((ng, NU)))
        solver.set("lg", range(N), np.full(ng, -0.1))
        solver.set("ug", range(N), np.full(ng, 0.1))
    if soft:
        for k in range(N + 1):
            nbu = NU if k < N else 0
            idx = ([nbu] if k > 0 else []) + (
                [nbu + (NBX if k > 0 else 0) + j for j in range(ng)] if k < N else []
            )
            if idx:
                solver.set("idxs", k, np.array(idx))
                for name, value in (("zl", 1.0), ("zu", 1.0), ("Zl", 0.1), ("Zu", 0.1)):
                    solver.set(name, k, np.full(len(idx), value))


def dims_for(ng: int, soft: bool) -> OcpQpDims:
    return OcpQpDims.create(
        N,
        [0] + [NX] * N,
        NU,
        nbx=[0] + [NBX] * N,
        nbu=NU,
        ng=[ng] * N + [0],
        nsbx=[0] + [int(soft)] * N,
        nsg=[ng if soft else 0] * N + [0],
    )


@pytest.mark.parametrize(("ng", "soft"), [(0, False), (NG, False), (NG, True)], ids=["boxes", "rows", "soft"])
def test_random_qps_have_hpipms_solution(ng: int, soft: bool) -> None:
    dims = dims_for(ng, soft)
    ours = RiccatiQpSolver(dims, iter_max=50, **TIGHT)
    theirs = OcpQpSolver(dims, mode="robust", iter_max=100, warm_start=False, **TIGHT)
    for solver in (ours, theirs):
        random_qp(solver, ng, soft, seed=3)
        assert solver.solve() == 0, solver.stats
    np.testing.assert_allclose(ours.u_traj(), theirs.u_traj(), rtol=0, atol=1e-7)
    np.testing.assert_allclose(ours.x_traj(first=1), theirs.x_traj(first=1), rtol=0, atol=1e-7)
    active = np.abs(ours.u_traj()) > 0.5 - 1e-6
    assert active.any()  # the input boxes bind: the inequality part of the method was exercised
    for k in (0, N // 2):
        for name, value in ours.lam(k).items():
            np.testing.assert_allclose(value, theirs.lam(k)[name], rtol=0, atol=1e-6, err_msg=f"{name}[{k}]")


def test_iteration_counts_are_hpipms_on_box_qps() -> None:
    """The same method as HPIPM's ``speed`` preset (the one the RTI uses): on QPs with boxes only (no
    general rows, where their linear algebra could differ at a collapsed μ), the iteration counts are
    HPIPM's to within one. Before its step rules (one step length, a fixed 0.995 fraction, no
    conditional corrector) they were not, and the RTI's hot starts behaved differently."""
    dims = dims_for(0, False)
    counts = []
    for seed in range(1, 9):
        ours = RiccatiQpSolver(dims, iter_max=50, **TIGHT)
        theirs = OcpQpSolver(dims, mode="speed", iter_max=50, warm_start=False, **TIGHT)
        for solver in (ours, theirs):
            random_qp(solver, 0, False, seed=seed)
            assert solver.solve() == 0, (seed, solver.stats)
        assert ours.stats is not None and theirs.stats is not None
        counts.append((ours.stats.iterations, theirs.stats.iterations))
    assert all(abs(a - b) <= 1 for a, b in counts), counts
    assert sum(a == b for a, b in counts) >= len(counts) // 2, counts


def test_equality_only_qp_is_one_newton_step() -> None:
    dims = dims_for(0, False)
    solver = RiccatiQpSolver(dims, **TIGHT)
    random_qp(solver, 0, False, seed=5)
    solver.set("lbu", range(N), np.full(NU, -np.inf))
    solver.set("ubu", range(N), np.full(NU, np.inf))
    solver.set("lbx", range(1, N + 1), np.full(NBX, -np.inf))
    solver.set("ubx", range(1, N + 1), np.full(NBX, np.inf))
    assert solver.solve() == 0
    assert solver.stats is not None and solver.stats.iterations == 1


def test_hot_start_after_a_shift_starts_from_the_shifted_iterate() -> None:
    dims = dims_for(NG, True)
    solver = RiccatiQpSolver(dims, **TIGHT)
    random_qp(solver, NG, True, seed=7)
    assert solver.solve() == 0
    u = solver.u_traj().copy()
    assert solver.shift_warm_start()
    np.testing.assert_array_equal(solver.u_traj()[:-1], u[1:])
    np.testing.assert_array_equal(solver.u_traj()[-1], u[-1])
    solver.solve()
    assert solver.stats is not None and solver.stats.warm_started
    # a failed solve leaves nothing to shift: the next one is cold
    solver.set("b", 0, np.full(NX, 1e300))
    assert solver.solve(iter_max=3) != 0
    assert not solver.shift_warm_start() and not solver.has_warm_start


def test_bad_input_is_refused_with_a_clear_error() -> None:
    with pytest.raises(ValueError, match="RTI's QP structure"):
        RiccatiQpSolver(OcpQpDims.create(N, NX, NU, nbu=NU))  # stage 0 with states
    solver = RiccatiQpSolver(dims_for(0, False))
    with pytest.raises(ValueError, match="non-finite"):
        solver.set("Q", 2, np.full((NX, NX), np.nan))
    with pytest.raises(ValueError, match="NaN bound"):
        solver.set("lbu", 0, np.full(NU, np.nan))
    with pytest.raises(ValueError, match="every input"):
        solver.set("idxbu", 0, np.arange(NU)[::-1])
    with pytest.raises(ValueError, match="soft input boxes"):
        RiccatiQpSolver(dims_for(NG, True)).set("idxs", 0, np.array([0, 1, 2]))
    ocp = Ocp(RigConfig(), OcpSpec.aerial("no-jerk", horizon=10))
    for hpipm_only in ({"advanced_step": True}, {"condensing_block": 3}, {"mode": "balance"}):
        with pytest.raises(ValueError, match="tangential predictor"):
            RtiBackend(ocp, qp_solver="riccati", **hpipm_only)  # type: ignore[arg-type]
        assert RtiBackend(ocp, **hpipm_only).qp_solver == "hpipm"  # type: ignore[arg-type]
    assert RtiBackend(ocp).qp_solver == "riccati"
    with pytest.raises(ValueError, match="qp_solver must be"):
        RtiBackend(ocp, qp_solver="osqp")


# ---------------------------------------------------------------------------------------------- in the RTI


@pytest.mark.parametrize(
    ("spec", "goal"),
    [(OcpSpec.aerial("analytic-jerk"), FigureEight()), (OcpSpec.dynamic("circle"), Circle())],
    ids=["analytic-jerk", "dynamic-circle"],
)
def test_the_rti_start_up_gives_the_same_command_with_either_qp_solver(
    cfg: RigConfig, spec: OcpSpec, goal: object
) -> None:
    ocp = Ocp(cfg, spec)
    state, torque = hover_start(cfg)
    commands = []
    for qp_solver in ("hpipm", "riccati"):
        controller = NmpcController(ocp, RtiBackend(ocp, qp_solver=qp_solver), goal)  # type: ignore[arg-type]
        cmd = controller.step(0.0, state, torque)
        assert cmd.success
        commands.append(cmd.torque_nm)
    np.testing.assert_allclose(commands[1], commands[0], rtol=0, atol=1e-4)  # the torque frame's resolution


def test_rti_soft_height_box_is_the_height_at_every_stage(cfg: RigConfig) -> None:
    """Stage N's slack belongs to the height too: stage N has no input boxes before its state boxes, so its
    HPIPM index is the height's place among the state boxes (it once pointed at the fourth torque)."""
    ocp = Ocp(cfg, OcpSpec.aerial("no-jerk", horizon=10))
    height_box = int(np.flatnonzero(ocp.x_box_idx == 2)[0])
    hpipm = RtiBackend(ocp, qp_solver="hpipm").qp
    assert hpipm._buf["idxs"].blocks[ocp.horizon].tolist() == [height_box]
    assert hpipm._buf["idxs"].blocks[1].tolist() == [ocp.nu + height_box]
    ours = RtiBackend(ocp, qp_solver="riccati").qp
    ours._update_soft()
    assert np.all(ours._soft[1:, ocp.nu + height_box] == 1.0) and ours._soft.sum() == ocp.horizon


@pytest.mark.slow
@pytest.mark.parametrize(
    ("spec", "goal", "duration_s"),
    [
        (OcpSpec.aerial("analytic-jerk"), FigureEight(), 0.3),
        (OcpSpec.aerial("jerk-bounds"), FigureEight(), 0.3),
        (OcpSpec.dynamic("circle"), Circle(), 0.2),
    ],
    ids=["analytic-jerk", "jerk-bounds", "dynamic-circle"],
)
def test_riccati_rti_closed_loop_matches_ipopt_within_half_a_percent(
    cfg: RigConfig, spec: OcpSpec, goal: object, duration_s: float
) -> None:
    ref = simulate(cfg, spec, goal, duration_s, solver="ipopt").summary  # type: ignore[arg-type]
    fast = simulate(cfg, spec, goal, duration_s, solver="rti", solver_options={"qp_solver": "riccati"})  # type: ignore[arg-type]
    s = fast.summary
    assert s["solver_failures"] <= ref["solver_failures"] == 0
    assert s["closed_loop_cost"] == pytest.approx(ref["closed_loop_cost"], rel=5e-3)
    lim = cfg.limits
    assert s["max_abs_torque_rate_nmps"] <= lim.torque_rate_max_nmps * (1 + 1e-5)
    assert lim.torque_min_nm - 1e-5 <= s["torque_nm"]["min"] and s["torque_nm"]["max"] <= lim.torque_max_nm
    if spec.jerk_bound == "analytic":
        assert s["max_abs_jerk_mps3"] <= lim.jerk_max_mps3 * (1 + 1e-5)
