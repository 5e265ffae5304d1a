"""The on-disk cache of solved plans: one JSON file per problem key (every input), written
atomically (temporary file + os.replace) and merged under a file lock, so concurrent writers are safe.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from .transcription import Plan, _Setup


CACHE_VERSION = 1  # bump when a change alters cached results


def cache_dir() -> Path:
    """FLEXLINK_CACHE_DIR, else ~/.cache/flexlink: where solved moves are cached."""
    return Path(os.environ.get("FLEXLINK_CACHE_DIR") or Path.home() / ".cache" / "flexlink")


def _bound_key(bound: float | None) -> str:
    return "none" if bound is None else repr(float(bound))


def _cache_file(where, kind: str, key: str) -> Path:
    """The cache file of problem `kind` for `key` (a JSON string of every input) under `where`
    (True: `cache_dir()`, or a directory)."""
    root = cache_dir() if where is True else Path(where)
    return root / kind / (hashlib.sha256(key.encode()).hexdigest()[:24] + ".json")


def _read_cached(path: Path, key: str) -> dict | None:
    """The cached record at `path` if it was stored for `key`, else None."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("key") == key else None


def _write_cached(path: Path, record: dict) -> None:
    """Stores `record` at `path` atomically: a temporary file in the same directory, then
    os.replace, so a reader never sees a partial file (concurrent evaluations share the cache)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(record, f)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def _locked(path: Path):
    """An exclusive advisory lock on `path`.lock for a read-modify-write (no-op without fcntl)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: writes stay atomic, a concurrent merge may lose an entry
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


class _Cache:
    """One JSON file per manoeuvre (keyed by every input): {bound: {steps, lower, peak, torques}}.

    where: True (`cache_dir()`), a directory, or None (in memory only: a frontier still seeds each
    bound from the ones it solved before). `put` merges under a file lock, so concurrent writers
    of the same manoeuvre keep each other's bounds.
    """

    def __init__(self, s: _Setup, where):
        self.key = json.dumps({"v": CACHE_VERSION, "params": dataclasses.asdict(s.params), "theta0": s.theta0,
                               "target": s.target, "max_torque": s.max_torque, "control_dt": s.control_dt,
                               "sim_dt": s.sim_dt}, sort_keys=True, default=list)
        self.path = None if where is None else _cache_file(where, "time_optimal", self.key)
        self.memory: dict = {}

    def _load(self) -> dict:
        if self.path is None:
            return self.memory
        data = _read_cached(self.path, self.key)
        return data.get("moves", {}) if data is not None else {}

    def get(self, bound):
        return self._load().get(_bound_key(bound))

    @staticmethod
    def _looser(b, bound) -> bool:
        return b is None or (bound is not None and b >= bound)

    def bracket(self, bound):
        """(lo infeasible, hi feasible, hi torques) from cached bounds: a tighter bound is never faster."""
        lo, hi, hi_tq = None, None, None
        for k, v in self._load().items():
            b = None if k == "none" else float(k)
            tighter = bound is None and b is None or (bound is not None and b is not None and b <= bound)
            if self._looser(b, bound):
                lo = max(lo or 0, v["lower"])
            if tighter and (hi is None or v["steps"] < hi):
                hi, hi_tq = v["steps"], np.asarray(v["torques"])
        return lo, hi, hi_tq

    def guess(self, bound) -> int | None:
        """A step count likely feasible for `bound`, from the tightest looser solved bound (N_l steps,
        peak p_l): N_l·p_l/bound. On the paper manoeuvre's frontier, which falls about as
        bound^-0.3..-0.9, it overestimates by 5-50 %; an overestimate costs a few cheap feasible
        probes, an underestimate an expensive infeasible one. None without a looser bound."""
        if bound is None:
            return None
        best = None
        for k, v in self._load().items():
            b = None if k == "none" else float(k)
            if self._looser(b, bound) and (best is None or min(v["peak"], b or math.inf) < best[1]):
                best = (v["steps"], min(v["peak"], b or math.inf))
        if best is None:
            return None
        return int(math.ceil(best[0] * max(1.0, best[1] / bound)))

    def put(self, bound, plan: Plan, lower: int) -> None:
        entry = {"steps": plan.steps, "lower": int(lower), "peak": plan.max_tip_deflection,
                 "solve_time": plan.solve_time, "torques": plan.torques.tolist()}
        if self.path is None:
            self.memory[_bound_key(bound)] = entry
            return
        with _locked(self.path):
            moves = self._load()
            moves[_bound_key(bound)] = entry
            _write_cached(self.path, {"key": self.key, "moves": moves})
