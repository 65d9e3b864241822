"""Realtime HIL-loop benchmark: each controller flies the virtual rig on the wall clock for a while.

Reports, per controller: cycle jitter, feedback latency (last encoder frame in → last torque frame out),
deadline misses, solve overruns, fallbacks and faults; prints a Markdown table and writes JSON.

    python tools/bench_loop.py [--duration 60] [--quick] [--solver rti] [--json out.json]

The virtual rig runs in the same process (its 1 kHz tick thread shares the interpreter with the loop),
which is harder on the loop than a rig on its own bus.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

from cdpr_hil.app import RunOptions, fly
from cdpr_hil.config import RigConfig
from cdpr_hil.paper import paper_cases


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0, help="seconds of flight per controller")
    p.add_argument("--quick", action="store_true", help="5 s per controller")
    p.add_argument("--solver", default="rti")
    p.add_argument("--case", action="append", default=None, help="paper case names (default: all six)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    duration = 5.0 if args.quick else args.duration
    cfg = RigConfig()
    cases = paper_cases()
    names = args.case or list(cases)
    rows = []
    for name in names:
        case = cases[name]
        t0 = time.perf_counter()
        s = fly(
            cfg,
            case.spec,
            case.goal(cfg),
            duration,
            RunOptions(solver=args.solver, clock="realtime", signals=False),
        )
        rows.append(
            {
                "case": name,
                "solver": args.solver,
                "period_ms": case.spec.step_s * 1e3,
                "steps": s["steps"],
                "wall_s": time.perf_counter() - t0,
                "cycle_jitter_ms": s["cycle_jitter_ms"],
                "feedback_latency_ms": s["feedback_latency_ms"],
                "solve_ms": s["solve_ms"],
                "deadline_misses": s["deadline_misses"],
                "solve_overruns": s["solve_overruns"],
                "solver_fallbacks": s["solver_fallbacks"],
                "faults": [f["name"] for f in s["faults"]],
                "final_state": s["final_state"],
            }
        )
        print(f"{name}: done in {rows[-1]['wall_s']:.1f} s", file=sys.stderr)
    print(
        "| case | solver | h (ms) | steps | jitter p50/p99/max (ms) | latency p50/p99/max (ms) "
        "| solve p50/p99 (ms) | misses | overruns | fallbacks | faults |\n" + "|---" * 11 + "|"
    )
    for r in rows:
        j, lat, sv = r["cycle_jitter_ms"], r["feedback_latency_ms"], r["solve_ms"]
        print(
            f"| {r['case']} | {r['solver']} | {r['period_ms']:g} | {r['steps']} "
            f"| {j['p50']:.3f} / {j['p99']:.3f} / {j['max']:.3f} "
            f"| {lat['p50']:.3f} / {lat['p99']:.3f} / {lat['max']:.3f} "
            f"| {sv['p50']:.2f} / {sv['p99']:.2f} | {r['deadline_misses']} | {r['solve_overruns']} "
            f"| {r['solver_fallbacks']} | {', '.join(r['faults']) or '-'} |"
        )
    if args.json:
        meta = {
            "date": time.strftime("%Y-%m-%d"),
            "machine": platform.platform(),
            "python": platform.python_version(),
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"meta": meta, "duration_s": duration, "runs": rows}, indent=2) + "\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
