"""The ``cdpr-hil`` command.

Exit codes: 0 success, 1 the run ended in a fault, 2 bad usage (arguments, rig or goal files).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

EXIT_OK = 0
EXIT_FAULT = 1
EXIT_USAGE = 2


def _add_rig(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", type=Path, default=None, help="rig TOML file (default: the paper's rig)")


def _cmd_paper(args: argparse.Namespace) -> int:
    from cdpr_hil.config import load_rig
    from cdpr_hil.paper import reproduce

    cfg = load_rig(args.rig)
    reproduce(
        cfg, args.out, case_names=args.case, solver=args.solver, plant=args.plant, duration_s=args.duration
    )
    print(f"wrote {args.out / 'metrics.json'}, {args.out / 'metrics.md'} and one PNG per case")
    return EXIT_OK


def _cmd_sim(args: argparse.Namespace) -> int:
    import json

    from cdpr_hil.closed_loop import simulate
    from cdpr_hil.config import load_rig
    from cdpr_hil.goals import goal_from_name
    from cdpr_hil.ocp import OcpSpec

    cfg = load_rig(args.rig)
    goal = goal_from_name(args.scenario, start_m=cfg.home.position_m)
    variant = args.variant or ("analytic-jerk" if not goal.preview else "dynamic")
    if variant == "dynamic":
        spec = OcpSpec.dynamic("circle" if args.scenario == "circle" else "point-to-point")
    else:
        spec = OcpSpec.aerial(variant)
    if args.horizon:
        spec = spec.with_(horizon=args.horizon)

    import numpy as np

    from cdpr_hil.telemetry import CycleRecord, open_sink

    def progress(k: int, total: int) -> None:
        if k % max(1, total // 20) == 0 or k == total:
            print(f"\r  {k}/{total} steps", end="", file=sys.stderr, flush=True)

    sink = open_sink(args.rrd, viewer=args.viewer, serve=args.serve, cfg=cfg, recording_name="cdpr-hil sim")
    radius = cfg.rig.winch_radius_m
    step_ms = spec.step_s * 1e3

    def observe(k: int, t_s: float, state: np.ndarray, cmd, jerk: np.ndarray) -> None:
        plan = None if cmd.plan is None else cmd.plan.states[:, :3]
        solve_ms = cmd.solve_s * 1e3
        sink.log_cycle(
            CycleRecord(
                cycle=k,
                t_s=t_s,
                position_m=state[:3],
                velocity_mps=state[3:6],
                goal_m=goal.position(t_s),
                torque_nm=cmd.torque_nm,
                tension_n=cmd.torque_nm / radius,
                torque_rate_nmps=cmd.torque_rate_nmps,
                jerk_mps3=jerk,
                plan_positions_m=plan,
                solve_ms=solve_ms,
                cycle_slack_ms=step_ms - solve_ms,
                fallback=cmd.fallback,
            )
        )
        if cmd.fallback:
            sink.log_event(t_s, "warn", f"solve failed ({cmd.status}): previous plan applied")

    with sink:
        sink.log_event(0.0, "info", f"sim start: {goal.name}, {spec.variant}, {args.solver}")
        r = simulate(
            cfg,
            spec,
            goal,
            args.duration,
            solver=args.solver,
            plant=args.plant,
            progress=progress,
            observer=observe,
        )
        sink.log_event(args.duration, "info", "sim end")
    print(file=sys.stderr)
    s = r.summary
    print(
        f"{goal.name} with {spec.variant} ({s['solver']}, {s['plant']} plant): {s['steps']} steps, "
        f"RMS error {s['rms_position_error_m']:.4f} m, max |jerk| {s['max_abs_jerk_mps3']:.1f} m/s³, "
        f"torque {s['torque_nm']['min']:.3f}..{s['torque_nm']['max']:.3f} N·m, "
        f"solve p50/p99 {s['solve_ms']['p50']:.1f}/{s['solve_ms']['p99']:.1f} ms, "
        f"failures {s['solver_failures']}"
    )
    if args.summary:
        args.summary.parent.mkdir(parents=True, exist_ok=True)
        args.summary.write_text(json.dumps(s, indent=2) + "\n")
        print(f"wrote {args.summary}")
    if args.rrd:
        print(f"wrote {args.rrd} (open it with: cdpr-hil view {args.rrd})")
    return EXIT_OK


def _cmd_view(args: argparse.Namespace) -> int:
    from cdpr_hil.telemetry import view

    return int(view(args.file, web=args.web) or 0)


def _cmd_protocol(args: argparse.Namespace) -> int:
    from firmware_protocol import busload

    return int(busload.run(args) or 0)


def build_parser() -> argparse.ArgumentParser:
    from cdpr_hil.paper import paper_cases

    parser = argparse.ArgumentParser(
        prog="cdpr-hil", description="Real-time NMPC of a suspended cable-driven parallel robot, over CAN."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("paper", help="reproduce the paper's six closed-loop cases (Fig. 2-7)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument(
        "--case", action="append", choices=list(paper_cases()), help="a case to run (repeatable; default all)"
    )
    p.add_argument("--solver", default="ipopt", help="solver backend (default: ipopt, the paper's)")
    p.add_argument("--plant", choices=["euler", "rk4"], default="euler", help="plant integrator")
    p.add_argument("--duration", type=float, default=None, help="seconds per case (default: the paper's 5 s)")
    _add_rig(p)
    p.set_defaults(func=_cmd_paper)

    from cdpr_hil.nmpc import BACKENDS
    from cdpr_hil.ocp import VARIANTS

    p = sub.add_parser("sim", help="fly a scenario with the NMPC on the simulated rig")
    p.add_argument(
        "--scenario", default="figure8", help="figure8, circle, point-to-point or a t,x,y,z CSV file"
    )
    p.add_argument("--variant", choices=VARIANTS, default=None, help="controller (default by scenario)")
    p.add_argument("--solver", choices=list(BACKENDS), default="ipopt", help="solver backend")
    p.add_argument("--duration", type=float, default=5.0, help="simulated seconds (default 5)")
    p.add_argument("--horizon", type=int, default=None, help="override the horizon N")
    p.add_argument("--plant", choices=["euler", "rk4"], default="rk4", help="plant integrator")
    p.add_argument("--summary", type=Path, default=None, help="write the run summary as JSON")
    p.add_argument("--rrd", type=Path, default=None, help="record rerun telemetry to this .rrd file")
    p.add_argument("--viewer", action="store_true", help="spawn the rerun viewer and stream to it")
    p.add_argument("--serve", action="store_true", help="serve telemetry over gRPC + web viewer (prints URL)")
    _add_rig(p)
    p.set_defaults(func=_cmd_sim)

    p = sub.add_parser("view", help="open a recorded .rrd in the rerun viewer")
    p.add_argument("file", type=Path)
    p.add_argument("--web", action="store_true", help="open the web viewer instead of the native one")
    p.set_defaults(func=_cmd_view)

    try:
        from firmware_protocol import busload
    except ImportError:  # the protocol package is optional for the maths-only commands
        busload = None
    if busload is not None:
        p = sub.add_parser("protocol", help="the CAN frame list and the bus load budget")
        busload.add_arguments(p)
        p.set_defaults(func=_cmd_protocol)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from cdpr_hil.config import ConfigError
    from cdpr_hil.goals import GoalFileError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except (ConfigError, GoalFileError) as exc:
        print(f"cdpr-hil: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("cdpr-hil: interrupted", file=sys.stderr)
        return EXIT_FAULT


if __name__ == "__main__":
    sys.exit(main())
