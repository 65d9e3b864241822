"""The real-time backend: a Gauss–Newton real-time iteration (RTI) with HPIPM, on the same :class:`Ocp`.

Each control step solves one QP: the OCP linearised along the shifted previous plan, its cost by the
Gauss–Newton Hessian of the sum of squares (no second derivatives), solved by HPIPM's Riccati-based
interior point method with the previous iterate (primal, multipliers and slacks) shifted by one stage as
its warm start. The full step is taken: its result is the new plan.

The QP is in absolute variables, so the bounds are constants (set once) and the shifted iterate is a
meaningful warm start::

    s_{k+1} = A_k s_k + B_k u_k + (f̄ − A_k s̄_k − B_k ū_k)
    ‖r̄ + J_s (s − s̄) + J_u (u − ū)‖²  →  Q = 2 J_sᵀJ_s, S = 2 J_uᵀJ_s, R = 2 J_uᵀJ_u, q, r from the rest
    lb ≤ c̄ + C (s − s̄) + D (u − ū) ≤ ub   (the jerk bound; soft, as in the IPOPT problem)

All stage matrices come from one mapped CasADi function, compiled to native code once and cached
(:mod:`cdpr_hil.codegen`).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import casadi as ca
import numpy as np

from cdpr_hil import codegen
from cdpr_hil.hpipm import OcpQpDims, OcpQpSolver
from cdpr_hil.nmpc import _SLACK_L2, Plan, SolveResult
from cdpr_hil.ocp import Ocp


def stage_functions(ocp: Ocp) -> tuple[ca.Function, ca.Function]:
    """The QP data of stages 0..N−1 (mapped) and of the terminal stage, as CasADi functions."""
    nx, nu = ocp.nx, ocp.nu
    s = ca.SX.sym("s", nx)
    u = ca.SX.sym("u", nu)
    g = ca.SX.sym("g", 3)
    f = ocp.dynamics(s, u)
    a_mat, b_mat = ca.jacobian(f, s), ca.jacobian(f, u)
    r = ocp.residual(s, u, g)
    js, ju = ca.jacobian(r, s), ca.jacobian(r, u)
    r_lin = r - js @ s - ju @ u  # the residual's affine part in absolute variables
    c = ocp.path(s, u)
    c_mat, d_mat = ca.jacobian(c, s), ca.jacobian(c, u)
    c_lin = c - c_mat @ s - d_mat @ u
    stage = ca.Function(
        "cdpr_rti_stage",
        [s, u, g],
        [
            a_mat,
            b_mat,
            f - a_mat @ s - b_mat @ u,
            2 * js.T @ js,
            2 * ju.T @ js,
            2 * ju.T @ ju,
            2 * js.T @ r_lin,
            2 * ju.T @ r_lin,
            c_mat,
            d_mat,
            c_lin,
        ],
        ["s", "u", "g"],
        ["A", "B", "b", "Q", "S", "R", "q", "r", "C", "D", "c0"],
    )
    rn = ocp.terminal_residual(s, g)
    jn = ca.jacobian(rn, s)
    terminal = ca.Function(
        "cdpr_rti_terminal", [s, g], [2 * jn.T @ jn, 2 * jn.T @ (rn - jn @ s)], ["s", "g"], ["Q", "q"]
    )
    return stage.map(ocp.horizon, "serial"), terminal


def _unstack(mat: ca.DM | np.ndarray, rows: int, n_stages: int) -> np.ndarray:
    """A mapped output (rows × cols·N) as N stacked (rows × cols) blocks."""
    a = np.asarray(mat)
    return a.reshape(rows, n_stages, -1).transpose(1, 0, 2)


class RtiBackend:
    """One Gauss–Newton QP per step, by HPIPM, warm-started; see the module docstring."""

    name = "rti"

    def __init__(
        self,
        ocp: Ocp,
        compile: bool = True,
        mode: str = "speed",
        iter_max: int = 100,
        warm_start: str = "primal",
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.ocp = ocp
        n_stages, nx, nu, nc = ocp.horizon, ocp.nx, ocp.nu, ocp.n_path
        stage, terminal = stage_functions(ocp)
        if compile:
            stage, terminal = codegen.compiled(stage, log), codegen.compiled(terminal, log)
        self._stage, self._terminal = stage, terminal

        nbx_box = ocp.x_box_idx.size
        soft_x = np.flatnonzero(ocp.x_soft)
        soft_path = np.flatnonzero(ocp.path_soft)
        nbx = [nx] + [nbx_box] * n_stages  # stage 0: every state fixed to the measurement
        ng = [nc] * n_stages + [0]
        nsbx = [0] + [soft_x.size] * n_stages
        nsg = [soft_path.size] * n_stages + [0]
        dims = OcpQpDims.create(n_stages, nx, nu, nbx=nbx, nbu=nu, ng=ng, nsbx=nsbx, nsg=nsg)
        self.qp = OcpQpSolver(dims, mode=mode, iter_max=iter_max, warm_start=warm_start)  # type: ignore[arg-type]
        qp = self.qp

        # Constant data: indices, boxes, penalties.
        qp.set("idxbu", range(n_stages), np.arange(nu))
        qp.set("lbu", range(n_stages), ocp.u_lb)
        qp.set("ubu", range(n_stages), ocp.u_ub)
        qp.set("idxbx", 0, np.arange(nx))
        stages_1n = range(1, n_stages + 1)
        qp.set("idxbx", stages_1n, ocp.x_box_idx)
        qp.set("lbx", stages_1n, ocp.x_lb)
        qp.set("ubx", stages_1n, ocp.x_ub)
        for k in range(n_stages + 1):
            nbu_k = nu if k < n_stages else 0
            idxs = []
            if k > 0:
                idxs += [nbu_k + int(i) for i in soft_x]
            if k < n_stages:
                idxs += [nbu_k + nbx[k] + int(j) for j in soft_path]
            if not idxs:
                continue
            weights = []
            if k > 0:
                weights += list(ocp.x_slack_weight[soft_x])
            if k < n_stages:
                weights += list(ocp.path_slack_weight[soft_path])
            qp.set("idxs", k, np.array(idxs))
            qp.set("Zl", k, np.full(len(idxs), 2.0 * _SLACK_L2))
            qp.set("Zu", k, np.full(len(idxs), 2.0 * _SLACK_L2))
            qp.set("zl", k, np.array(weights))
            qp.set("zu", k, np.array(weights))
        if nc:
            self._path_lb = np.tile(ocp.path_lb, (n_stages, 1))
            self._path_ub = np.tile(ocp.path_ub, (n_stages, 1))
        self._had_success = False

    def solve(self, s0: np.ndarray, goals_m: np.ndarray, guess: Plan) -> SolveResult:
        ocp, qp = self.ocp, self.qp
        n_stages, nx, nu, nc = ocp.horizon, ocp.nx, ocp.nu, ocp.n_path
        t0 = time.perf_counter()
        states = guess.states.copy()
        states[0] = s0
        inputs = guess.inputs
        goals_m = np.asarray(goals_m)
        # goals_m[k − 1] belongs to state k; stage 0's state is fixed, so its goal term is a constant.
        stage_goals = np.vstack([goals_m[:1], goals_m[:-1]])
        a, b, bb, q_mat, s_mat, r_mat, q, r, c_mat, d_mat, c0 = self._stage(
            states[:-1].T, inputs.T, stage_goals.T
        )
        q_n, q_vec_n = self._terminal(states[-1], goals_m[-1])
        stages = range(n_stages)
        qp.set("A", stages, _unstack(a, nx, n_stages))
        qp.set("B", stages, _unstack(b, nx, n_stages))
        qp.set("b", stages, np.asarray(bb).T)
        qp.set("Q", stages, _unstack(q_mat, nx, n_stages))
        qp.set("S", stages, _unstack(s_mat, nu, n_stages))
        qp.set("R", stages, _unstack(r_mat, nu, n_stages))
        qp.set("q", stages, np.asarray(q).T)
        qp.set("r", stages, np.asarray(r).T)
        qp.set("Q", n_stages, np.asarray(q_n))
        qp.set("q", n_stages, np.asarray(q_vec_n).ravel())
        if nc:
            c0 = np.asarray(c0).T
            qp.set("C", stages, _unstack(c_mat, nc, n_stages))
            qp.set("D", stages, _unstack(d_mat, nc, n_stages))
            qp.set("lg", stages, self._path_lb - c0)
            qp.set("ug", stages, self._path_ub - c0)
        qp.set("lbx", 0, s0)
        qp.set("ubx", 0, s0)
        if self._had_success and qp.has_warm_start:
            qp.shift_warm_start()
        status = qp.solve()
        stats = qp.stats
        new_states = qp.x_traj().copy()
        new_inputs = qp.u_traj().copy()
        success = status == 0 and bool(np.all(np.isfinite(new_inputs)) and np.all(np.isfinite(new_states)))
        self._had_success = success
        plan = Plan(states=new_states, inputs=new_inputs) if success else guess
        return SolveResult(
            plan=plan,
            success=success,
            status=stats.status_name,
            iterations=stats.iterations,
            solve_s=time.perf_counter() - t0,
            qp_s=stats.time_s,
        )
