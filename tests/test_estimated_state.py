"""`EstimatedStatePolicy`: a full-state policy fed the Kalman estimate of the sensor observation (certainty
equivalence); `lqg` is the LQR on it, and the shipped full-state policy runs on it from the sensors."""

import json
from pathlib import Path

import numpy as np
import pytest

import flexlink_gym  # noqa: F401
from agents import sensor_report
from agents.baselines import EstimatedStatePolicy, LQGPolicy, LQRPolicy
from agents.rollout import rollout
from flexlink_gym.manoeuvres import PAPER_MANOEUVRE, Manoeuvre
from flexlink_gym.sensors import SensorLayout
from flexlink_gym.task import ObservationLayout

SHORT = Manoeuvre(theta0=0.0, target=0.2, duration=0.1, horizon=0.3, residual_window=0.1)  # 60 control steps
SENSORS = {"observation": "sensors", "sensors": {}}
ROOT = Path(__file__).resolve().parents[1]


class Recorder:
    """A full-state policy that records what it is fed and answers with the LQR's torque."""

    def __init__(self, has_memory: bool):
        self.lqr, self.has_memory, self.seen = LQRPolicy(), has_memory, []

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        self.seen.append((np.array(obs), state, None if episode_start is None else np.array(episode_start)))
        u, _ = self.lqr.predict(obs)
        return u, (len(self.seen) if self.has_memory else state)


def test_the_lqr_on_the_estimate_is_lqg_bit_for_bit():
    """EstimatedStatePolicy(LQRPolicy()) and LQGPolicy() drive the same sensor episode (reset seed 3: the same
    noise) to the same torques, bit for bit, and end in the same filter state."""
    ours = rollout(EstimatedStatePolicy(LQRPolicy()), SHORT, SENSORS, seed=3)
    lqg = rollout(LQGPolicy(), SHORT, SENSORS, seed=3)
    assert np.array_equal(ours.torque, lqg.torque) and len(ours.torque) == 60
    assert ours.metrics == lqg.metrics


@pytest.mark.parametrize("memory", [False, True])
def test_the_policy_is_fed_the_estimate_then_the_task_features(memory):
    """Each call feeds the policy [x̂ (the filter's estimate after this observation), target, θ0, time, τ_prev]
    in the state layout; a policy with memory gets its own state back in the pair and `episode_start`, and a
    starting row restarts the filter at rest at its θ0."""
    inner = Recorder(memory)
    policy = EstimatedStatePolicy(inner)
    lay, state_lay = SensorLayout(), ObservationLayout(2)
    obs = np.array([[0.01, 2e-5, 0.2, 0.0, 0.0, 1.0], [0.3, -1e-5, -0.4, 0.3, 0.0, -2.0]], np.float32)
    _, state = policy.predict(obs, None, np.array([True, True]))
    obs2 = obs.copy()
    obs2[:, lay.time] = 0.005
    torque, state2 = policy.predict(obs2, state, np.array([False, True]))
    filter_state = state2[0] if memory else state2
    fed, inner_state, starts = inner.seen[-1]
    assert fed.shape == (2, state_lay.size) and torque.shape == (2, 1)
    for row in range(2):
        kf = policy.kalman_filter(float(obs2[row, lay.target]))
        assert np.array_equal(fed[row, state_lay.state], kf.estimate(filter_state[row:row + 1])[0])
    assert np.array_equal(fed[:, state_lay.target:], obs2[:, lay.target:].astype(np.float64))
    assert np.array_equal(filter_state[1], policy.kalman_filter(float(obs2[1, lay.target])).initial_state(float(obs2[1, lay.theta0]))[0])  # restarted
    first = state[0] if memory else state
    assert not np.array_equal(filter_state[0], first[0])  # corrected by its readings and τ_prev
    if memory:
        assert inner_state == 1 and state2[1] == 2 and starts.tolist() == [False, True]


def test_bad_observations_are_refused():
    policy = EstimatedStatePolicy(LQRPolicy())
    with pytest.raises(ValueError, match=r"obs has shape \(10,\): expected \(6,\) or \(N, 6\)"):
        policy.predict(np.zeros(10))
    with pytest.raises(ValueError, match="non-finite"):
        policy.predict(np.full(6, np.nan))


def test_the_shipped_full_state_policy_runs_from_the_sensors():
    """agents/pretrained on lqg's estimate (default sensors, reset seed 0) settles the paper manoeuvre within
    1.15x of itself on the state, with less residual than lqg, and ends within the 2 mrad band; on the state its
    numbers are those of its committed evaluation."""
    from agents.policy import load_policy

    policy = load_policy(ROOT / "agents" / "pretrained", sensors={})
    assert isinstance(policy, EstimatedStatePolicy) and not policy.has_memory
    assert policy.env_kwargs["observation"] == "sensors" and policy.env_kwargs["sensors"]["encoder_counts"] == 8192
    runs = sensor_report.run_all({"paper_manoeuvre": PAPER_MANOEUVRE}, ("lqg",), estimated=policy)
    got = sensor_report.report(runs)["manoeuvres"]["paper_manoeuvre"]
    shipped = json.loads((ROOT / "agents" / "pretrained" / "evaluation" / "evaluation.json").read_text())
    assert got["ppo_state"]["settling_time"] == pytest.approx(shipped["paper_manoeuvre"]["ppo"]["settling_time"])
    assert got["ppo_kf"]["settling_time"] <= 1.15 * got["ppo_state"]["settling_time"]
    assert got["ppo_kf"]["settling_time"] < got["lqg"]["settling_time"]
    assert got["ppo_kf"]["residual_tip_amplitude"] < got["lqg"]["residual_tip_amplitude"]
    assert got["ppo_kf"]["final_angle_error"] <= 2e-3


def test_ahead_of_lqg_counts_draw_by_draw():
    """A draw counts when the row settles earlier and leaves less residual on that same draw."""
    row = {"settling_time": [0.2, 0.3, None, 0.2], "residual_tip_amplitude": [1e-4, 1e-4, 1e-4, 5e-4]}
    lqg = {"settling_time": [0.4, 0.25, 0.4, None], "residual_tip_amplitude": [2e-4, 2e-4, 2e-4, 4e-4]}
    assert sensor_report.ahead_of_lqg(row, lqg) == 1  # draw 0; 1 settles later, 2 never, 3 more residual
    table = sensor_report.noise_table({"m": {"lqg": lqg, "ppo_kf": row}}).splitlines()
    assert table[2].startswith("| m | lqg | 4 | ") and table[2].endswith(" | 0.400 | – |")
    assert table[3].endswith(" | 1 | 0.500 | 1 |")  # one draw never settles; worst residual 0.5 mm


def test_a_sensor_run_is_refused_on_the_estimate():
    from agents.policy import load_policy

    with pytest.raises(ValueError, match=r"sensors=\{\} is invalid for run_dir=.*observation='sensors'"):
        load_policy(ROOT / "agents" / "pretrained_sensors", sensors={})
    with pytest.raises(SystemExit):
        sensor_report.main(["--on-estimate", str(ROOT / "agents" / "pretrained_sensors")])


def test_a_history_policy_runs_on_the_estimate():
    """agents/pretrained_payload (a history of 8 steps: memory) from the sensors: its state is the pair (filter
    state, history), and the episode through `agents.rollout` equals one stepped by hand with that pair."""
    import gymnasium as gym

    from agents.policy import load_policy

    policy = load_policy(ROOT / "agents" / "pretrained_payload", sensors={})
    assert policy.has_memory
    run = rollout(policy, SHORT, policy.env_kwargs)
    kwargs = {k: v for k, v in policy.env_kwargs.items() if not k.endswith("_range")}
    env = gym.make("FlexLink-v0", **kwargs, episode_duration=SHORT.horizon)
    obs, _ = env.reset(seed=0, options={"theta0": SHORT.theta0, "target": SHORT.target})
    state, torques = None, []
    for k in range(len(run.torque)):
        torque, state = policy.predict(obs, state, np.array([k == 0]))
        assert isinstance(state, tuple) and state[0].shape == (1, 6) and state[1].shape[0] == 1
        obs, _, terminated, truncated, info = env.step(np.asarray(torque, np.float32).reshape(1))
        torques.append(info["torque"])
    assert np.array_equal(np.array(torques), run.torque)


# ---------------------------------------------------------------------------------------------
# the filter bank over payloads

def _bank_run(bank_ratios, true_ratio, steps=40, seed=0):
    """Drive a noisy sensor env on the payload plant `true_ratio` with the LQR on the bank's estimate; returns
    (bank, its state after each observation)."""
    import gymnasium as gym

    from agents.payload_report import plant

    policy = EstimatedStatePolicy(LQRPolicy(), plants=[plant(r, 0.0) for r in bank_ratios])
    env = gym.make("FlexLink-v0", observation="sensors", params=plant(true_ratio, 0.0))
    obs, _ = env.reset(seed=seed, options={"theta0": 0.0, "target": 0.3})
    states, state = [], None
    for k in range(steps):
        torque, state = policy.predict(obs, state, np.array([k == 0]))
        states.append(state)
        obs, *_ = env.step(np.asarray(torque, np.float32).reshape(1))
    return policy.kalman_filter(float(obs[SensorLayout().target])), states


def test_the_bank_finds_the_payload_it_holds_from_the_sag():
    """On a plant whose payload (0.3 of the link's mass) is one of the bank's (0, 0.3, 0.6), the probability of
    that plant passes 0.99 within 3 steps and stays there: the root strain of the sagging link tells the
    payloads apart (a tip load of 0.3 of the link's mass adds P·L·h/(2EI) = 1.3e-4 of static root strain,
    130x the 1 µε noise)."""
    bank, states = _bank_run((0.0, 0.3, 0.6), 0.3)
    p = np.array([bank.probabilities(s)[0] for s in states])
    assert np.allclose(p.sum(axis=1), 1.0)
    assert np.all(p[3:, 1] > 0.99) and np.allclose(p[0], 1 / 3)
    x_mid = bank.filters[1].estimate(bank._parts(states[-1])[0][1])
    assert np.allclose(bank.estimate(states[-1]), x_mid, rtol=0, atol=1e-6 * np.abs(x_mid).max())


def test_a_bank_of_one_plant_is_that_plants_filter():
    from flexlink_gym.estimation import KalmanFilterBank, SensorKalmanFilter

    bank = KalmanFilterBank([None], 0.3)
    kf = SensorKalmanFilter(None, 0.3)
    state_b, state_k = bank.initial_state([0.0]), kf.initial_state([0.0])
    readings = np.array([[0.002, 1e-5]])
    for torque in (5.0, 3.0, -1.0):
        state_b, state_k = bank.update(state_b, [torque], readings), kf.update(state_k, [torque], readings)
    assert np.array_equal(bank.estimate(state_b), kf.estimate(state_k))
    assert bank.memory_size == kf.memory_size + 1 and bank.probabilities(state_b)[0, 0] == 1.0


def test_bad_banks_are_refused():
    from flexlink_gym.estimation import KalmanFilterBank

    with pytest.raises(ValueError, match=r"plants=\[\] is invalid"):
        KalmanFilterBank([], 0.3)
    with pytest.raises(ValueError, match="floor"):
        KalmanFilterBank([None, None], 0.3, floor=0.6)
    with pytest.raises(ValueError, match="params and plants are both given"):
        EstimatedStatePolicy(LQRPolicy(), params={}, plants=[None])


def test_the_default_bank_holds_the_nominal_link_and_no_report_payload():
    from agents import payload_report as pr

    assert pr.bank_ratios(8) == pr.BANK_PAYLOAD_RATIOS and len(pr.BANK_PAYLOAD_RATIOS) == 8
    report_ratios = (set(pr.GRID_PAYLOAD_RATIOS) | set(pr.HELDOUT_PAYLOAD_RATIOS)) - {0.0}  # 0: the nominal link
    assert pr.bank_ratios(8)[0] == 0.0
    for n in (8, 30, 60):
        assert min(abs(r - q) for r in pr.bank_ratios(n) for q in report_ratios) > 1e-3
    for bad in (1, 0, 2.5, True):
        with pytest.raises(ValueError, match=rf"plants={bad!r} is invalid"):
            pr.bank_ratios(bad)
    with pytest.raises(SystemExit):
        pr.main(["--on-estimate", str(ROOT / "agents" / "pretrained_payload"), "--bank-plants", "1"])


def test_on_estimate_rows_on_one_payload_point():
    """payload_report's rows for a full-state policy (here the LQR): ppo_kf_true is built on the point's own plant
    and equals EstimatedStatePolicy(params=that plant) run directly; ppo_kf runs the bank."""
    from agents import payload_report as pr
    from agents.baselines import LQIPolicy, AdaptiveLQRPolicy

    params = pr.plant(0.3, 0.01)
    rows = pr.estimated_rows(LQRPolicy())
    policies = {"lqr": LQRPolicy(), "lqi": LQIPolicy(), "adaptive_lqr": AdaptiveLQRPolicy()}
    got = pr.evaluate_point(params, SHORT, policies, rows)
    direct = rollout(EstimatedStatePolicy(LQRPolicy(), params=params), SHORT, SENSORS, params).metrics
    assert got["ppo_kf_true"] == dict(direct)
    assert set(got) >= {"ppo_kf", "ppo_kf_true", "lqi"} and got["ppo_kf"] != got["ppo_kf_true"]
