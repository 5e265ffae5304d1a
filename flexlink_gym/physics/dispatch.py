"""Which RK4 kernel runs a batch: the serial one or the multi-threaded one, chosen by timing both.

On a machine whose cores are shared with other work, the multi-threaded kernel can be several
times slower than the serial one (its threads wait for a core the other work holds), and faster
again when the load goes. `Adaptive` therefore times the kernels on the live batch and runs the
faster one:

- each batch shape (rows, state size, coefficient rows) has its own choice;
- a probe runs each other kernel for a block of `switch_in` + `probes` consecutive calls and
  times the last `probes` of them, then compares their mean time with the running mean of the
  chosen kernel's recent calls (throughput is set by the mean, so a kernel whose threads stall
  now and then loses even when some of its calls are fast). The first calls after a switch are
  not typical: under load, the multi-threaded kernel's first calls wake sleeping workers and wait
  for a core, and the serial kernel's first calls still enjoy the scheduler's credit of a thread
  that slept; interleaving single calls would favour the serial kernel every time;
- probes recur every `period` calls; the period doubles, up to `max_period`, while the choice
  stands, and falls back to `period` when it changes;
- every call of the chosen kernel is timed too, and when their running mean exceeds `slack` ×
  the probe's figure (load appeared), the next call probes at once;
- a call's time is its cycle: from its start to the start of the next call of the same batch,
  so the caller's own work in between counts (capped at `cycle_cap` × the kernel's time, so that
  a pause of the caller is not a sample). On a loaded machine the kernel's threads change how
  the scheduler treats the caller's thread afterwards: the multi-threaded kernel can win the
  step as a whole while it only ties inside the kernel;
- probes are paid from a budget: calls of the choice earn `budget` × their time, a probe spends
  what its calls of the other kernels took beyond the choice's time. While the budget is spent
  no probe starts, so on a noisy machine probing costs at most about `budget` of the run time.

The kernels compute the same numbers row by row, so the choice changes speed only, never results.
`Adaptive.mode` ("auto", or a kernel's name to force it) serves benchmarks.

`launch_threads` starts numba's threading layer with OpenMP workers that sleep rather than spin
while they wait for work (`OMP_WAIT_POLICY=PASSIVE`, unless the environment sets
`OMP_WAIT_POLICY` or `GOMP_SPINCOUNT`), so that idle workers do not take a shared core from the
process that is running. On a 2-core machine, libgomp's default (spin for a few ms, then sleep)
runs the multi-threaded step up to ~1.5× the serial one when the machine is quiet but collapses to
0.1–0.3× when another process is busy; passive workers give ~1.05× quiet and stay ≥ 1× loaded.
`GOMP_SPINCOUNT=300000` restores libgomp's default (the dispatcher still falls back to serial).
"""

from __future__ import annotations

import contextlib
import os
import time
from typing import Callable, Sequence

import numba


def launch_threads() -> str:
    """Start numba's threading layer once (idempotent); returns its name ("omp", "tbb", "workqueue")."""
    own = "OMP_WAIT_POLICY" not in os.environ and "GOMP_SPINCOUNT" not in os.environ
    if own:
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"  # read by libgomp when the layer loads it
    try:
        numba.get_num_threads()  # loads the threading layer
    finally:
        if own:
            del os.environ["OMP_WAIT_POLICY"]
    return numba.threading_layer()


class _Choice:
    __slots__ = ("kernel", "period", "countdown", "plan", "samples", "ref", "mean", "calls", "credit",
                 "start", "pending")

    def __init__(self, kernel: int, period: int) -> None:
        self.kernel = kernel
        self.period = period
        self.countdown = 0  # calls left before the next probe; 0: probe now
        self.plan: list[tuple[int, bool]] = []  # (kernel, timed) calls left in the current probe
        self.samples: dict[int, list[float]] = {}
        self.ref = 0.0  # the chosen kernel's figure at the last probe [s]
        self.mean = 0.0  # running mean of the chosen kernel's time since then [s]
        self.calls = 0  # calls of the chosen kernel since the last probe
        self.credit = 0.0  # probe budget left [s]: earned by calls of the choice, spent by probes
        self.start = 0.0  # clock at the start of the last timed call
        self.pending: tuple | None = None  # (kernel, "choice", "switch" or "probe", kernel time)


class Adaptive:
    """Call one of `kernels` (same signature, same results) with the arguments of a batch step.

    kernels: name -> callable(x, tau, h, substeps, coef); the first one is the initial choice.
    period, max_period: calls between probes after a change of choice / at most while it stands.
    probes: timed calls of a kernel in a probe, after `switch_in` untimed ones.
    slack: slow-down of the chosen kernel that triggers a probe.
    budget: fraction of the run time that probes may cost.
    cycle_cap: a call's cycle counts up to this multiple of its kernel time.
    clock: seconds as a float (injectable for tests).
    on_first_call: run once, before the first kernel call (`launch_threads` for the core).
    """

    def __init__(self, kernels: dict[str, Callable], *, period: int = 128, max_period: int = 1024,
                 probes: int = 8, switch_in: int = 4, slack: float = 1.5, budget: float = 0.03,
                 cycle_cap: float = 4.0,
                 clock: Callable[[], float] = time.perf_counter,
                 on_first_call: Callable[[], object] | None = None) -> None:
        if len(kernels) < 1:
            raise ValueError(f"kernels={kernels!r} is invalid: expected at least one kernel")
        if period < 1 or max_period < period:
            raise ValueError(f"period={period!r}, max_period={max_period!r} are invalid: "
                             "expected 1 <= period <= max_period")
        if probes < 1:
            raise ValueError(f"probes={probes!r} is invalid: expected an integer >= 1")
        if switch_in < 0:
            raise ValueError(f"switch_in={switch_in!r} is invalid: expected an integer >= 0")
        if not slack > 1.0:
            raise ValueError(f"slack={slack!r} is invalid: expected a number > 1")
        if not 0.0 < budget < 1.0:
            raise ValueError(f"budget={budget!r} is invalid: expected a fraction in (0, 1)")
        if not cycle_cap >= 1.0:
            raise ValueError(f"cycle_cap={cycle_cap!r} is invalid: expected a number >= 1")
        self.names: tuple[str, ...] = tuple(kernels)
        self._kernels: Sequence[Callable] = tuple(kernels.values())
        self.period, self.max_period, self.probes, self.slack = period, max_period, probes, slack
        self.budget, self.cycle_cap, self.switch_in = budget, cycle_cap, switch_in
        self.clock = clock
        self._warm = [False] * len(self._kernels)  # first call of a kernel loads or compiles it: untimed
        self._choices: dict[tuple, _Choice] = {}
        self._forced: int | None = None
        self._on_first_call = on_first_call
        self.probe_count = 0

    # -- mode -------------------------------------------------------------------------------------
    @property
    def mode(self) -> str:
        return "auto" if self._forced is None else self.names[self._forced]

    @mode.setter
    def mode(self, value: str) -> None:
        for c in self._choices.values():
            c.pending = None  # a cycle that spans a change of mode is not a sample
        if value == "auto":
            self._forced = None
        elif value in self.names:
            self._forced = self.names.index(value)
        else:
            raise ValueError(f"mode={value!r} is invalid: expected one of {('auto',) + self.names}")

    @contextlib.contextmanager
    def forced(self, value: str):
        """Run with `mode = value` inside the block, then restore the previous mode."""
        before = self.mode
        self.mode = value
        try:
            yield self
        finally:
            self.mode = before

    def choice(self, x, coef) -> str:
        """Name of the kernel the next call with this batch shape would run (outside probes)."""
        c = self._choices.get((x.shape, coef.shape[0]))
        return self.names[0 if c is None else c.kernel]

    def choices(self) -> dict[tuple, str]:
        """The current choice for every batch key seen: ((rows, state size), coefficient rows) -> name."""
        return {key: self.names[c.kernel] for key, c in self._choices.items()}

    # -- call -------------------------------------------------------------------------------------
    def __call__(self, x, tau, h, substeps, coef) -> None:
        args = (x, tau, h, substeps, coef)
        if self._on_first_call is not None:
            hook, self._on_first_call = self._on_first_call, None
            hook()
        if self._forced is not None:
            self._call(self._forced, args)
            return
        now = self.clock()
        key = (x.shape, coef.shape[0])
        c = self._choices.get(key)
        if c is None:
            c = self._choices[key] = _Choice(0, self.period)
        if c.pending is not None:  # the previous call's cycle ends now
            k, kind, kernel_dt = c.pending
            c.pending = None
            self._record(c, k, kind, min(now - c.start, self.cycle_cap * kernel_dt))
        if c.countdown <= 0 and not c.plan:
            if c.credit < 0.0:
                c.countdown = 16  # the probe budget is spent: look again later
            else:  # start a probe: a block of calls of each other kernel (and of the choice if new)
                n = len(self._kernels)
                order = [(c.kernel + 1 + i) % n for i in range(n - 1)]
                if c.calls < 8:
                    order.append(c.kernel)
                block = [False] * self.switch_in + [True] * self.probes  # switch-in calls: untimed
                c.plan = [(k, timed) for k in order for timed in block]
                c.samples = {k: [] for k in order}
        if c.plan:
            k, timed = c.plan.pop(0)
            kind = "probe" if timed else "switch"
        else:
            c.countdown -= 1
            k, kind = c.kernel, "choice"
        if not self._warm[k]:  # numba loads or compiles the kernel: untimed, and not a probe call
            self._call(k, args)
            self._warm[k] = True
            if kind != "choice":
                c.plan.insert(0, (k, timed))
            return
        c.start = now
        t0 = self.clock()
        self._kernels[k](*args)
        c.pending = (k, kind, self.clock() - t0)

    def _call(self, k: int, args) -> None:
        self._kernels[k](*args)
        self._warm[k] = True

    def _record(self, c: _Choice, k: int, kind: str, dt: float) -> None:
        if kind == "choice":
            if k != c.kernel:
                return
            c.calls += 1
            c.mean += (dt - c.mean) / min(c.calls, 8)  # running mean over ~8 calls
            c.credit = min(c.credit + self.budget * dt, 16.0 * c.ref)
            if c.calls >= 8 and c.mean > self.slack * c.ref:
                c.countdown = 0  # the chosen kernel slowed down: probe (budget permitting)
            return
        if k != c.kernel and c.ref > 0.0:
            c.credit -= max(0.0, dt - c.ref)  # what the probe cost beyond running the choice
        if kind == "probe":
            c.samples[k].append(dt)
            if not c.plan:
                self._decide(c)

    def _decide(self, c: _Choice) -> None:
        self.probe_count += 1
        figure = {k: sum(v) / len(v) for k, v in c.samples.items()}
        if c.kernel not in figure:
            figure[c.kernel] = c.mean  # the choice: the running mean of its recent calls
        best = min(figure, key=lambda k: (figure[k], k != c.kernel))  # a tie keeps the choice
        c.period = min(2 * c.period, self.max_period) if best == c.kernel else self.period
        c.kernel = best
        c.countdown = c.period
        c.ref = figure[best]
        c.mean = figure[best]
        c.calls = 0
