"""``cdpr-hil bench``: a thin front for ``tools/bench_nmpc.py`` (IPOPT vs the real-time RTI in closed loop).

The benchmark lives with the other tools in the repository; this module loads it from there, so the
command works from a source checkout (the editable install), and says so otherwise.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from functools import lru_cache
from pathlib import Path
from types import ModuleType

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "bench_nmpc.py"


@lru_cache(maxsize=1)
def _tool() -> ModuleType | None:
    if not SCRIPT.is_file():
        return None
    spec = importlib.util.spec_from_file_location("cdpr_hil_bench_nmpc", SCRIPT)
    if spec is None or spec.loader is None:
        return None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


def add_arguments(parser: argparse.ArgumentParser) -> None:
    tool = _tool()
    if tool is not None:
        tool.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    tool = _tool()
    if tool is None:
        print(f"cdpr-hil bench: {SCRIPT} not found (the benchmark needs a source checkout)", file=sys.stderr)
        return 2
    return int(tool.run(args))
