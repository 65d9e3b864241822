"""Compiled CasADi functions, cached on disk by the hash of their generated C source.

The key is the generated source itself (plus the compiler command and the casadi version), so every
change that matters — rig, horizon, step, variant, weights, library version — gives a new entry, and
nothing that does not matter forces a rebuild. Each entry holds the shared library and a manifest with
its SHA-256; an entry whose library is missing, truncated or altered is rebuilt, never loaded.

The cache lives in ``$CDPR_HIL_CACHE`` or ``~/.cache/cdpr-hil``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import casadi as ca

COMPILER_FLAGS = ("-O2", "-fPIC", "-shared")


def cache_dir() -> Path:
    return Path(os.environ.get("CDPR_HIL_CACHE") or Path.home() / ".cache" / "cdpr-hil")


def _compiler() -> str:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return name
    raise RuntimeError("no C compiler found (set CC): the real-time solver compiles its model functions")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _source(fn: ca.Function) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        name = f"{fn.name()}.c"
        cg = ca.CodeGenerator(name, {"with_header": False})
        cg.add(fn)
        cg.generate(tmp + os.sep)
        return (Path(tmp) / name).read_text()


def entry_for(fn: ca.Function) -> tuple[Path, str, str]:
    """(cache directory of ``fn``, its key, its C source)."""
    source = _source(fn)
    key_text = "\n".join([ca.__version__, " ".join(COMPILER_FLAGS), source])
    key = hashlib.sha256(key_text.encode()).hexdigest()[:24]
    return cache_dir() / f"{fn.name()}-{key}", key, source


def _valid(entry: Path, key: str) -> bool:
    try:
        manifest = json.loads((entry / "manifest.json").read_text())
        lib = entry / manifest["library"]
        return manifest.get("key") == key and lib.is_file() and _sha256(lib) == manifest["sha256"]
    except (OSError, ValueError, KeyError, TypeError):
        return False


def compiled(fn: ca.Function, log: Callable[[str], None] | None = None) -> ca.Function:
    """``fn`` compiled to native code: from the cache if a valid entry exists, else built now."""
    entry, key, source = entry_for(fn)
    lib = entry / f"{fn.name()}.so"
    if not _valid(entry, key):
        build(fn, entry, key, source, log)
    try:
        return ca.external(fn.name(), str(lib))
    except RuntimeError:
        # A library that verifies but does not load (e.g. built on another machine): rebuild once.
        build(fn, entry, key, source, log)
        return ca.external(fn.name(), str(lib))


def build(
    fn: ca.Function, entry: Path, key: str, source: str, log: Callable[[str], None] | None = None
) -> Path:
    """Compile into a temporary directory, then move it into place, so a crash never leaves half an entry."""
    log = log or (lambda msg: print(msg, file=sys.stderr))
    entry.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    log(f"cdpr-hil: compiling {fn.name()} (once per rig and controller; cached in {entry.parent}) ...")
    tmp = Path(tempfile.mkdtemp(prefix=f".{fn.name()}-", dir=entry.parent))
    try:
        c_file = tmp / f"{fn.name()}.c"
        c_file.write_text(source)
        lib = tmp / f"{fn.name()}.so"
        cmd = [_compiler(), *COMPILER_FLAGS, str(c_file), "-o", str(lib), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling {fn.name()} failed ({' '.join(cmd)}):\n{proc.stderr[-2000:]}")
        manifest = {
            "key": key,
            "library": lib.name,
            "sha256": _sha256(lib),
            "casadi": ca.__version__,
            "command": cmd[:-3],
            "built_s": round(time.perf_counter() - t0, 3),
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2))
        if entry.exists():
            shutil.rmtree(entry)
        tmp.rename(entry)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    log(f"cdpr-hil: compiled {fn.name()} in {time.perf_counter() - t0:.1f} s")
    return entry
