"""The one rollout loop of the physics package: `LinkSimulator.rollout` (controller, control_dt, zero-order hold)."""

import numpy as np
import pytest

from flexlink_gym import FiniteElementLink, FlexibleLink, FlexLinkEnv, LinkParams
from flexlink_gym.defaults import CONTROL_DT, SIM_DT


@pytest.fixture(scope="module")
def link():
    return FlexibleLink(LinkParams())


def test_simulate_is_the_rollout_of_its_torques(link):
    tau = np.where(np.arange(300) < 100, 20.0, -5.0)
    a = link.simulate(tau, t_final=0.3, dt=1e-3)
    b = link.rollout(lambda k, x: tau[k], 0.3, 1e-3)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.torque, tau)
    c = link.simulate(lambda t: 20.0 if t < 0.1 - 1e-12 else -5.0, t_final=0.3, dt=1e-3)
    np.testing.assert_array_equal(c.x, a.x)


def test_torque_is_held_over_each_control_step(link):
    calls = []

    def controller(k, x):
        calls.append((k, x.copy()))
        return 10.0 + k

    tr = link.rollout(controller, 0.05, CONTROL_DT, dt=SIM_DT)
    ratio = round(CONTROL_DT / SIM_DT)
    assert [k for k, _ in calls] == list(range(10)) and tr.x.shape == (51, 6)
    np.testing.assert_array_equal(tr.torque, np.repeat(10.0 + np.arange(10), ratio))
    for k, x in calls:  # the controller sees the state at the start of its step
        np.testing.assert_array_equal(x, tr.x[k * ratio])


def test_rollout_matches_the_env_under_the_same_controller():
    env = FlexLinkEnv()
    obs, info = env.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
    states = [info["state"]]
    for k in range(40):
        obs, *_, info = env.step(np.array([25.0 - k], np.float32))
        states.append(info["state"])
    tr = env.task.link.rollout(lambda k, x: float(np.float32(25.0 - k)), 0.2, CONTROL_DT, substeps=env.task.substeps)
    np.testing.assert_array_equal(tr.x, np.array(states))


def test_stop_ends_the_run_after_the_step_it_sees(link):
    seen = []

    def stop(k, x, tau):
        seen.append(k)
        return x[0] > 0.05

    tr = link.rollout(lambda k, x: 30.0, 1.0, CONTROL_DT, stop=stop)
    assert tr.theta[-1] > 0.05 >= tr.theta[-2] and seen == list(range(len(tr.torque)))
    assert tr.t.shape == tr.theta.shape == (len(tr.torque) + 1,)


def test_a_non_finite_state_ends_the_run_unrecorded():
    fe = FiniteElementLink(LinkParams(), n_elements=4)
    tr = fe.rollout(lambda k, x: 1e300 if k >= 3 else 5.0, 0.1, CONTROL_DT, substeps=fe.substeps_for(CONTROL_DT))
    assert len(tr.torque) == 3 and np.all(np.isfinite(tr.x))


@pytest.mark.parametrize("kwargs, match", [
    (dict(control_dt=0.0015, dt=0.001), "control_dt=0.0015"),
    (dict(control_dt=0.005, dt=0.0), "dt=0.0"),
    (dict(control_dt=0.005, substeps=0), "substeps=0"),
    (dict(control_dt=0.005, substeps=2.0), "substeps=2.0"),
])
def test_bad_rollout_arguments_raise(link, kwargs, match):
    with pytest.raises(ValueError, match=match):
        link.rollout(lambda k, x: 0.0, 0.1, **kwargs)


# --- the agent side's episode loop (agents.rollout) ---------------------------------------------


class _RecordingPolicy:
    """Holds the link at the target's holding torque; records SB3's recurrent protocol as it is called."""

    def __init__(self, torque: float):
        self.torque, self.calls, self.resets = torque, [], 0

    def reset(self):
        self.resets += 1

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        self.calls.append((state, bool(np.asarray(episode_start).item()), deterministic))
        return np.array([self.torque], dtype=np.float32), len(self.calls)  # the state: the calls so far


@pytest.mark.parametrize("plant", ["env", "fe"])
def test_agent_rollout_threads_the_recurrent_state_and_episode_start(plant):
    """SB3's protocol: state returned by one call is passed to the next, episode_start only on step 0."""
    from agents.rollout import fe_rollout, rollout
    from flexlink_gym.manoeuvres import Manoeuvre

    man = Manoeuvre(theta0=0.0, target=0.1, duration=0.05, horizon=0.1)  # 20 control steps of 5 ms
    policy = _RecordingPolicy(torque=0.0)
    run = (rollout if plant == "env" else fe_rollout)(policy, man, {})
    steps = len(run.torque)
    assert steps == 20 and len(run.t) == 21 and policy.resets == 1
    assert [c[0] for c in policy.calls] == [None] + list(range(1, steps))
    assert [c[1] for c in policy.calls] == [True] + [False] * (steps - 1)
    assert all(c[2] for c in policy.calls)
    if plant == "env":  # the video draws the states
        assert run.state.shape == (21, 2 + 2 * FlexibleLink().n)
        np.testing.assert_array_equal(run.state[:, 0], run.theta)  # θ of the true state, not the float32 observation
