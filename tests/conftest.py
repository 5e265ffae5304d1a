"""One private optimal-control cache per pytest run.

`FLEXLINK_CACHE_DIR` is set to a fresh temporary folder before any test module is collected (so
before anything solves), and every test and every subprocess a test starts (train.py, the sweep,
RL Zoo) shares it: a move solved once in a run is read back by the others, and no test reads or
writes the user's ~/.cache/flexlink, so the suite's cost does not depend on what that machine
solved before. The folder is removed when the run ends.

It also gives the fixture `committed`: the tolerance to which a rerun matches a result committed in a
shipped run directory.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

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


@pytest.fixture
def committed():
    """`committed(value)`: pytest.approx to a committed metric. A rerun on the CPU that wrote it is bit for
    bit; another CPU rounds the policy's and the physics' floating point differently (measured between an
    Intel Xeon and an AMD EPYC: 1e-5 relative on the payload run's grid metrics, 2e-7 rad on the sensor
    run's 0.27 mrad final angle error), so the bound is 1e-3 relative or 1e-6 absolute (rad, m)."""
    return lambda value: pytest.approx(value, rel=1e-3, abs=1e-6)
