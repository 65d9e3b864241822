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
