"""CasADi functions and NLP solvers compiled to C once, cached as shared libraries on disk.

An NLP solved by IPOPT over CasADi's virtual machine spends most of its time evaluating the
Hessian of the Lagrangian and the constraint Jacobian; the same functions as compiled C return
the same values (to rounding) several times faster. Compiling costs seconds (gcc, once per
library), so a library pays only when one is reused: the NLPs of `min_cost` take the plant, the
manoeuvre and the cost weights as parameters, so one library serves every plant, payload and
manoeuvre with the same shape (number of modes, steps, time steps).

`shared_library(name, key, generate)` returns the path of `name`_<hash of key>.so under
`cache_dir()`/compiled, compiling it first when no process has (written atomically: a temporary
file, then os.replace, so concurrent processes may build the same library and readers never load
a partial one). `compiler()` is the C compiler it uses; without one, `shared_library` returns
None and logs a warning once, and callers fall back to the virtual machine.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from .cache import cache_dir
from .transcription import ca

log = logging.getLogger(__package__)

#: gcc flags of every library (-O1 as the NMPC's step library; -O2/-O3 not measured here: each
#: build of the 200-step min_cost library takes ~40 s on the loaded 2-core machine)
CFLAGS = ("-O1", "-fPIC", "-shared")
_warned = False


def compiler() -> str | None:
    """The C compiler on the PATH (cc, gcc or clang, first found), or None."""
    for name in ("cc", "gcc", "clang"):
        path = shutil.which(name)
        if path:
            return path
    return None


def library_path(name: str, key: Sequence[Any]) -> Path:
    """Where the library `name` built from `key` lives: `cache_dir()`/compiled/name_<hash>.so, the
    hash over key, the CasADi version and the compiler flags."""
    digest = hashlib.sha256(json.dumps([list(key), ca.__version__, list(CFLAGS)], default=str).encode()).hexdigest()
    return cache_dir() / "compiled" / f"{name}_{digest[:24]}.so"


def shared_library(name: str, key: Sequence[Any], generate: Callable[[Path], Path]) -> Path | None:
    """The shared library of `name` for `key`, compiled from C on first use (None: no C compiler).

    generate(directory) writes the C source into `directory` and returns its path; it runs only
    when the library is not cached yet. key must hold everything that shapes the generated code.
    """
    global _warned
    lib = library_path(name, key)
    if lib.exists():
        return lib
    cc = compiler()
    if cc is None:
        if not _warned:
            log.warning("no C compiler (cc, gcc or clang) on the PATH: optimal-control solves run uncompiled, "
                        "several times slower")
            _warned = True
        return None
    lib.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=lib.parent, prefix=lib.stem + ".") as tmp:
        src = generate(Path(tmp))
        out = Path(tmp) / lib.name
        subprocess.run([cc, *CFLAGS, str(src), "-o", str(out), "-lm"], check=True, capture_output=True)
        os.replace(out, lib)
    log.info("compiled %s in %.1f s", lib.name, time.perf_counter() - t0)
    return lib


def compiled_function(f: "ca.Function", key: Sequence[Any]) -> "ca.Function":
    """`f` as compiled C loaded with `casadi.external` (f itself without a C compiler); key: what f
    was built from (its name and instruction count are added)."""

    def generate(directory: Path) -> Path:
        gen = ca.CodeGenerator(f"{f.name()}.c", {"with_header": False})
        gen.add(f)
        gen.generate(str(directory) + os.sep)
        return directory / f"{f.name()}.c"

    lib = shared_library(f.name(), [*key, f.name(), f.n_instructions()], generate)
    return f if lib is None else ca.external(f.name(), str(lib))


def solver_library(name: str, key: Sequence[Any], build: Callable[[], "ca.Function"]) -> Path | None:
    """The shared library of an NLP solver's functions (`Function.generate_dependencies`), for
    `casadi.nlpsol(name, plugin, path)`; build() makes the uncompiled solver, only when needed."""

    def generate(directory: Path) -> Path:
        solver = build()
        src = f"{name}.c"
        cwd = os.getcwd()
        os.chdir(directory)  # generate_dependencies writes into the working directory
        try:
            solver.generate_dependencies(src)
        finally:
            os.chdir(cwd)
        return directory / src

    return shared_library(name, key, generate)
