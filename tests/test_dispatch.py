"""The core's kernel dispatcher: its choice never changes results, and it runs the faster kernel."""

from __future__ import annotations

import os

import numpy as np
import pytest

from flexlink_gym import LinkFamily, LinkParams
from flexlink_gym.physics import core, dispatch


class FakeClock:
    """A clock that only moves when a fake kernel runs."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def fake(costs: dict[str, float], clock: FakeClock, log: list, **kw) -> dispatch.Adaptive:
    """A dispatcher over kernels that take costs[name] seconds of the fake clock (read at call time)."""
    def kernel(name):
        def run(*args):
            clock.t += costs[name]
            log.append(name)
        return run
    return dispatch.Adaptive({name: kernel(name) for name in costs}, clock=clock, **kw)


X = np.zeros((1024, 6))
COEF = np.zeros((1, 10))


def calls(d, count, x=X):
    for _ in range(count):
        d(x, None, 0.001, 5, COEF)


def batch(n_modes: int, rows: int, seed: int = 0):
    """Mixed rows: per-row hub inertia, payload and damping; random states and torques."""
    rng = np.random.default_rng(seed)
    fam = LinkFamily(LinkParams(n_modes=n_modes, damping_ratio=0.02))
    coef = fam.rows(rng.uniform(0.05, 0.2, rows), rng.uniform(0.0, 0.5, rows), rng.uniform(0.0, 0.1, rows))
    x = np.zeros((rows, 2 + 2 * n_modes))
    x[:, 0] = rng.uniform(-1.0, 1.0, rows)
    x[:, 1:] = rng.normal(0.0, 0.01, (rows, 1 + 2 * n_modes))
    return x, rng.uniform(-50.0, 50.0, rows), coef


@pytest.mark.parametrize("n_modes", [1, 2, 3])
@pytest.mark.parametrize("rows", [core.PARALLEL_MIN_BATCH, core.PARALLEL_MIN_BATCH + 1, 301, 1024])
def test_serial_and_parallel_kernels_give_identical_numbers(n_modes, rows):
    x, tau, coef = batch(n_modes, rows)
    out = {}
    for mode in ("serial", "parallel", "auto"):
        with core.DISPATCH.forced(mode):
            y = x.copy()
            for _ in range(20):
                core.step_inplace(y, tau, 0.005, 5, coef)
        out[mode] = y
    np.testing.assert_array_equal(out["parallel"], out["serial"])
    np.testing.assert_array_equal(out["auto"], out["serial"])
    shared = x.copy()  # one shared coefficient row too
    with core.DISPATCH.forced("parallel"):
        core.step_inplace(shared, tau, 0.005, 5, coef[:1])
    np.testing.assert_array_equal(shared, core.step(x, tau, 0.005, 5, np.repeat(coef[:1], rows, axis=0)))


def test_switching_kernels_mid_run_does_not_change_the_trajectory():
    """A dispatcher that alternates kernels every few calls gives the serial trajectory bit for bit."""
    x, tau, coef = batch(2, 300, seed=4)
    ref = x.copy()
    for _ in range(60):
        core._rk4_serial(ref, tau, 0.001, 5, coef, 1)
    clock, log = FakeClock(), []
    costs = {"parallel": 1.0, "serial": 2.0}
    d = dispatch.Adaptive(
        {"parallel": lambda *a: (core._rk4_parallel(*a, core._THREADS), log.append("parallel"),
                                 setattr(clock, "t", clock.t + costs["parallel"])),
         "serial": lambda *a: (core._rk4_serial(*a, 1), log.append("serial"),
                               setattr(clock, "t", clock.t + costs["serial"]))},
        clock=clock, period=4, max_period=4)
    y = x.copy()
    for k in range(60):
        if k % 10 == 0:
            costs["parallel"], costs["serial"] = costs["serial"], costs["parallel"]
        d(y, tau, 0.001, 5, coef)
    assert {"serial", "parallel"} <= set(log)
    np.testing.assert_array_equal(y, ref)


def test_picks_the_faster_kernel_from_fake_timings():
    for costs, faster in (({"parallel": 1.0, "serial": 3.0}, "parallel"), ({"parallel": 5.0, "serial": 2.0}, "serial")):
        clock, log = FakeClock(), []
        d = fake(costs, clock, log, period=16, probes=2)
        calls(d, 200)
        assert d.choice(X, COEF) == faster
        assert log[-1] == faster
        # after the first probe (warm-up calls and 2 timed calls of each), the faster one runs
        # except in the short periodic probes
        assert log.count(faster) > 0.9 * len(log)


def test_first_call_of_each_kernel_is_untimed_warm_up():
    """A first call (numba loads or compiles the kernel) that looks slow does not decide."""
    clock, log = FakeClock(), []
    costs = {"parallel": 1.0, "serial": 2.0}
    d = fake(costs, clock, log, period=16, probes=2, switch_in=1)
    calls(d, 4)  # the first probe: serial's warm-up, its switch-in call and 2 timed calls
    assert log == ["serial"] * 4
    costs["parallel"] = 100.0
    calls(d, 1)  # the parallel kernel's first call is slow
    costs["parallel"] = 1.0
    calls(d, 3)  # its switch-in call and 2 timed calls
    assert log == ["serial"] * 4 + ["parallel"] * 4
    calls(d, 1)  # the last call's cycle ends with the next call, which decides
    assert d.choice(X, COEF) == "parallel" and d.probe_count == 1


def test_a_probe_runs_a_block_of_consecutive_calls_of_the_other_kernel():
    clock, log = FakeClock(), []
    d = fake({"parallel": 1.0, "serial": 2.0}, clock, log, period=16, max_period=16, probes=3, switch_in=1)
    calls(d, 10 + 16)  # first probe: warm-up and 1 + 3 calls of each kernel; then 16 calls
    del log[:]
    calls(d, 4)  # the periodic probe: switch-in plus 3 timed serial calls in a row
    assert log == ["serial"] * 4
    calls(d, 16)
    assert log[4:] == ["parallel"] * 16


def test_adapts_when_load_appears_and_when_it_goes():
    clock, log = FakeClock(), []
    costs = {"parallel": 1.0, "serial": 1.6}  # idle machine: parallel wins
    d = fake(costs, clock, log, period=32, max_period=256, probes=2, slack=1.5)
    calls(d, 2000)
    assert d.choice(X, COEF) == "parallel"
    costs["parallel"] = 8.0  # another process takes a core: parallel stalls
    start = len(log)
    calls(d, 40)
    assert d.choice(X, COEF) == "serial"  # the slow-down of the running kernel triggers a probe
    assert log[start:].count("parallel") <= 16 + 2 + 2  # watched calls, then the probe
    calls(d, 2000)
    assert d.choice(X, COEF) == "serial"
    costs["parallel"] = 1.0  # load gone: a periodic probe finds it within max_period calls
    calls(d, 256 + 4)
    assert d.choice(X, COEF) == "parallel"


def test_probe_period_backs_off_while_the_choice_stands():
    clock, log = FakeClock(), []
    d = fake({"parallel": 8.0, "serial": 1.0}, clock, log, period=16, max_period=128, probes=2)
    calls(d, 5000)
    parallel_calls = log.count("parallel")
    # probes at 16, 32, 64, then every 128 calls, each with 2 timed calls of the slower kernel
    assert parallel_calls <= 1 + 2 * (3 + 5000 // 128 + 1)
    assert d.probe_count <= 3 + 5000 // 128 + 2


def test_probing_costs_at_most_its_budget_on_a_noisy_machine():
    """The serial kernel's time jumps about (so the watch fires often); the other kernel is 20× slower:
    the calls spent on it stay within the probe budget of the run time."""
    rng = np.random.default_rng(0)
    clock, log = FakeClock(), []
    spent = {"parallel": 0.0, "serial": 0.0}

    def kernel(name):
        def run(*args):
            dt = 20.0 if name == "parallel" else float(rng.choice([1.0, 1.0, 3.0]))
            clock.t += dt
            spent[name] += dt
            log.append(name)
        return run
    d = dispatch.Adaptive({"serial": kernel("serial"), "parallel": kernel("parallel")}, clock=clock,
                          period=32, probes=3, budget=0.03)
    calls(d, 20000)
    assert d.choice(X, COEF) == "serial"
    assert d.probe_count > 5  # the watch and the period keep probing...
    assert spent["parallel"] < 0.04 * clock.t  # ...within the 3 % budget (plus the first probe)


def test_a_kernel_that_stalls_now_and_then_loses_to_a_steady_one():
    """Two calls in three of the parallel kernel are fast, the third stalls (mean 2.33 vs 1.0):
    lucky probes may pick it, but its running mean sends the choice back, and the run takes
    little longer than the serial kernel alone would."""
    clock, log = FakeClock(), []
    count = [0]

    def parallel(*args):
        count[0] += 1
        clock.t += 6.0 if count[0] % 3 == 0 else 0.5
        log.append("parallel")

    def serial(*args):
        clock.t += 1.0
        log.append("serial")
    d = dispatch.Adaptive({"parallel": parallel, "serial": serial}, clock=clock, period=32, probes=3)
    calls(d, 20000)
    assert d.choice(X, COEF) == "serial"
    assert clock.t < 1.08 * 20000 * 1.0


def test_the_callers_work_between_calls_counts_and_a_pause_does_not_decide():
    """Both kernels take 1.0, but after the parallel one the caller's own work takes 0.2 instead of
    0.5 (the scheduler favours a thread that slept in the kernel): the step as a whole is faster
    with it. A long pause of the caller (a training phase) is capped and does not flip the choice."""
    clock, log = FakeClock(), []
    d = fake({"parallel": 1.0, "serial": 1.0}, clock, log, period=32, max_period=256)
    after = {"parallel": 0.2, "serial": 0.5}
    for k in range(3000):
        d(X, None, 0.001, 5, COEF)
        clock.t += after[log[-1]]
        if k % 500 == 499:
            clock.t += 1000.0  # the caller pauses
    assert d.choice(X, COEF) == "parallel"
    assert log[100:].count("serial") < 0.05 * len(log[100:])


def test_batch_shapes_have_their_own_choice_and_mode_can_be_forced():
    clock, log = FakeClock(), []
    costs = {"parallel": 1.0, "serial": 2.0}
    d = fake(costs, clock, log, period=16)
    small = np.zeros((300, 6))
    calls(d, 50)
    costs.update(parallel=2.0, serial=1.0)
    calls(d, 50, x=small)
    assert d.choice(X, COEF) == "parallel" and d.choice(small, COEF) == "serial"
    assert d.choices() == {((1024, 6), 1): "parallel", ((300, 6), 1): "serial"}
    with d.forced("serial"):
        assert d.mode == "serial"
        del log[:]
        calls(d, 10)
        assert log == ["serial"] * 10
    assert d.mode == "auto"
    with pytest.raises(ValueError, match="mode='fast'"):
        d.mode = "fast"


def test_bad_settings_raise_a_value_error_naming_them():
    k = {"serial": lambda *a: None}
    with pytest.raises(ValueError, match="period"):
        dispatch.Adaptive(k, period=0)
    with pytest.raises(ValueError, match="max_period"):
        dispatch.Adaptive(k, period=64, max_period=32)
    with pytest.raises(ValueError, match="probes"):
        dispatch.Adaptive(k, probes=0)
    with pytest.raises(ValueError, match="slack"):
        dispatch.Adaptive(k, slack=1.0)
    with pytest.raises(ValueError, match="budget"):
        dispatch.Adaptive(k, budget=0.0)
    with pytest.raises(ValueError, match="switch_in"):
        dispatch.Adaptive(k, switch_in=-1)
    with pytest.raises(ValueError, match="cycle_cap"):
        dispatch.Adaptive(k, cycle_cap=0.5)
    with pytest.raises(ValueError, match="kernels"):
        dispatch.Adaptive({})


def test_launch_threads_leaves_the_environment_as_it_was():
    before = os.environ.get("OMP_WAIT_POLICY")
    assert dispatch.launch_threads() in ("omp", "tbb", "workqueue")
    assert os.environ.get("OMP_WAIT_POLICY") == before
