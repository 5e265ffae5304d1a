"""One private optimal-control cache per pytest run.

`FLEXLINK_CACHE_DIR` is set to a fresh temporary folder before any test module is collected (so
before anything solves), and every test and every subprocess a test starts (train.py, the sweep,
RL Zoo) shares it: a move solved once in a run is read back by the others, and no test reads or
writes the user's ~/.cache/flexlink, so the suite's cost does not depend on what that machine
solved before. The folder is removed when the run ends.
"""

from __future__ import annotations

import os
import shutil
import tempfile

_CACHE_ENV = "FLEXLINK_CACHE_DIR"
_previous: str | None = None
_cache_dir: str | None = None


def pytest_configure(config):
    global _previous, _cache_dir
    _previous = os.environ.get(_CACHE_ENV)
    _cache_dir = tempfile.mkdtemp(prefix="flexlink-test-cache-")
    os.environ[_CACHE_ENV] = _cache_dir


def pytest_unconfigure(config):
    if _cache_dir is not None:
        shutil.rmtree(_cache_dir, ignore_errors=True)
    if _previous is None:
        os.environ.pop(_CACHE_ENV, None)
    else:
        os.environ[_CACHE_ENV] = _previous
