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
    noise) to the same torques and metrics, bit for bit."""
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
    restarted = policy.kalman_filter(float(obs2[1, lay.target])).initial_state(float(obs2[1, lay.theta0]))[0]
    assert np.array_equal(filter_state[1], restarted)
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
    # the run randomised the payload (0-0.8 kg) and the damping (0-0.03): the payload is identified at rest, then
    # refined, and a bank weighs four dampings over that range; the nominal run gets lqg's filter
    assert policy.identify_payload and policy.refine_payload and policy.damping_ratios == (0.0, 0.01, 0.02, 0.03)
    nominal = load_policy(ROOT / "agents" / "pretrained", sensors={})
    assert not nominal.identify_payload and nominal.damping_ratios is None
    memory = policy.kalman_filter(float(np.float32(SHORT.target))).memory_size
    assert memory == 2 + 4 * 6 + 4 * (1 + 6)  # [m̂_p, I, the four filters' ψ, the bank's weights and states]
    run = rollout(policy, SHORT, policy.env_kwargs)
    kwargs = {k: v for k, v in policy.env_kwargs.items() if not k.endswith("_range")}
    env = gym.make("FlexLink-v0", **kwargs, episode_duration=SHORT.horizon)
    obs, _ = env.reset(seed=0, options={"theta0": SHORT.theta0, "target": SHORT.target})
    state, torques = None, []
    for k in range(len(run.torque)):
        torque, state = policy.predict(obs, state, np.array([k == 0]))
        assert isinstance(state, tuple) and state[0].shape == (1, memory) and state[1].shape[0] == 1
        obs, _, terminated, truncated, info = env.step(np.asarray(torque, np.float32).reshape(1))
        torques.append(info["torque"])
    assert np.array_equal(np.array(torques), run.torque)


# ---------------------------------------------------------------------------------------------
# the payload identified from the strain at rest

@pytest.mark.parametrize("theta0", [0.0, 0.5, -0.4])
def test_the_payload_is_identified_from_the_static_root_strain(theta0):
    """Noiseless readings at rest: m̂_p is the true payload to 0.1 g for payloads of 0, 0.15 and 0.45 of the
    link's mass. The static strain changes by (h/2)·φ''(0)·cos θ0·∂q_s/∂m_p per kg (negative: the link sags
    down); the closed form of a cantilever under a tip load, g·L·h·cos θ0/(2EI), holds it to the 2-mode
    truncation error (4.4 %)."""
    import gymnasium as gym

    from agents.payload_report import plant
    from flexlink_gym.estimation import PayloadIdentifyingFilter
    from flexlink_gym.sensors import strip_thickness

    fine = {"strain_noise_std": 0.0, "adc_bits": 32}
    kf = PayloadIdentifyingFilter(None, 0.3, sensors=fine)
    p = kf.params
    for ratio in (0.0, 0.15, 0.45):
        env = gym.make("FlexLink-v0", observation="sensors", sensors=fine, params=plant(ratio, 0.0))
        obs, _ = env.reset(seed=0, options={"theta0": theta0, "target": 0.3})
        m_hat = kf.identify(float(obs[SensorLayout().theta0]), float(obs[SensorLayout().root_strain]))[0]
        assert m_hat == pytest.approx(ratio * p.link_mass, abs=1e-4)
    slope = kf.static_strain(1.0, theta0) - kf.static_strain(0.0, theta0)
    closed = p.gravity * p.length * strip_thickness(p.area, p.area_moment) * np.cos(theta0) / (2 * p.flexural_rigidity)
    assert -slope == pytest.approx(closed, rel=0.05) and abs(-slope / closed - 1) > 0.01  # the truncation error shows


def test_under_the_default_noise_the_payload_is_identified_to_a_few_grams():
    """1 µε of strain noise: over 20 reset seeds, m̂_p of a 0.3-ratio payload (0.434 kg) at θ0 = 0 is within 10 g
    on every draw; its spread is the noise over the slope (1e-6 / 2.8e-4 per kg = 3.6 g)."""
    import gymnasium as gym

    from agents.payload_report import plant
    from flexlink_gym.estimation import PayloadIdentifyingFilter

    kf = PayloadIdentifyingFilter(None, 0.3)
    true = plant(0.3, 0.0)
    env = gym.make("FlexLink-v0", observation="sensors", params=true)
    got = []
    for seed in range(20):
        obs, _ = env.reset(seed=seed, options={"theta0": 0.0, "target": 0.3})
        got.append(kf.identify(0.0, float(obs[SensorLayout().root_strain]))[0])
    err = np.array(got) - true.payload_mass
    assert np.all(np.abs(err) < 0.01) and 0.001 < np.std(err) < 0.007


def test_the_identified_filter_is_that_plants_filter_and_rows_keep_their_own():
    """Two rows with different payloads in one batch: each row's state is m̂_p, the information I = s²/R_ε of its
    reading, the sensitivity ψ = ∂x_s/∂m_p of the static state, then the state of a SensorKalmanFilter: the gain of
    the plant with the payload rounded to 10 g, on the model of the plant with the payload itself, stepped exactly
    as that filter alone; a row at a vertical link (cos θ0 ≈ 0) keeps payload 0 and I = 0. Without refining, m̂_p,
    I and ψ stay as they are."""
    from flexlink_gym.estimation import PayloadIdentifyingFilter, SensorKalmanFilter
    from flexlink_gym.physics.link import FlexibleLink

    kf = PayloadIdentifyingFilter(None, 0.3)
    e_light, e_heavy = kf.static_strain(0.1, 0.0), kf.static_strain(0.5, 0.0)
    readings0 = np.array([[0.0, e_light], [0.0, e_heavy], [np.pi / 2, 0.0]])
    state = kf.initial_state([0.0, 0.0, np.pi / 2], readings0)
    assert state[:, 0] == pytest.approx([0.1, 0.5, 0.0], abs=1e-6)
    slope = kf.static_strain(1.0, 0.0) - kf.static_strain(0.0, 0.0)
    variance = 1e-6**2 + (2 * 3e-3 / 2**16) ** 2 / 12  # the default 1 µε of noise and the 16-bit ADC's step
    assert state[:, 1] == pytest.approx([slope**2 / variance, slope**2 / variance, 0.0], rel=1e-9)
    sag = lambda m: FlexibleLink(kf.params.replace(payload_mass=m)).static_state(0.0)
    assert state[0, 2:8] == pytest.approx((sag(0.1 + 5e-3) - sag(0.1)) / 5e-3, rel=1e-9)
    assert state[0, 3] < 0  # a heavier payload sags the first mode further
    readings = np.array([[0.002, e_light], [0.003, e_heavy], [np.pi / 2, 1e-6]])
    new = kf.update(state, [5.0, 7.0, 1.0], readings)
    for row in range(3):
        grid = kf.filter_for(state[row, 0]).params.payload_mass  # m̂_p rounded to the gains' 10 g
        assert grid == pytest.approx(round(state[row, 0] / 0.01) * 0.01, abs=1e-12)
        model = FlexibleLink(kf.params.replace(payload_mass=state[row, 0]))
        alone = SensorKalmanFilter(kf.params.replace(payload_mass=grid), 0.3).on_rows(model.coef, model)
        assert np.array_equal(state[row, 8:], alone.initial_state([readings0[row, 0]])[0])
        step = alone.update(state[row:row + 1, 8:], [(5.0, 7.0, 1.0)[row]], readings[row:row + 1])
        assert np.array_equal(new[row, 8:], step[0]) and np.array_equal(new[row, :8], state[row, :8])
        assert np.array_equal(kf.estimate(new)[row], alone.estimate(step)[0])
    assert kf.memory_size == 2 + 6 + 6


def _oracle_move(true, target: float, seed: int, filters: list, steps: int = 200) -> list:
    """The LQR of the true plant from rest at θ0 = 0 to `target` [rad], on the true state, under the default
    sensors; each of `filters` (with `initial_state(θ0, readings)` and `update`) runs on the readings. Returns the
    filters' states after each step."""
    import gymnasium as gym

    lqr, layout = LQRPolicy(true), SensorLayout()
    env = gym.make("FlexLink-v0", observation="sensors", params=true)
    obs, info = env.reset(seed=seed, options={"theta0": 0.0, "target": target})
    states, record = [f.initial_state([0.0], obs[None, :2]) for f in filters], []
    for _ in range(steps):
        state_obs = np.concatenate([info["state"], obs[layout.target:]]).astype(np.float32)
        obs, *_, info = env.step(np.asarray(lqr.predict(state_obs)[0], np.float32).reshape(1))
        states = [f.update(s, [obs[layout.previous_torque]], obs[None, :2]) for f, s in zip(filters, states)]
        record.append(states)
    return record


def test_the_payload_sensitivity_is_the_derivative_of_the_filters_estimate():
    """ψ = ∂x̂/∂m_p carried by `correct_payload` over a 1 s move of the 0.3-ratio link is the finite difference of
    the estimates of two filters, of that payload and 5 g heavier, run on the same readings, to 2 % of its largest
    entry at every step (the gain's own change with m_p is what it neglects), and the information it adds up is
    Σ gᵀΣ⁻¹g of the two filters' predicted strains to 2 %."""
    from agents.payload_report import plant
    from flexlink_gym.estimation import PayloadIdentifyingFilter, SensorKalmanFilter

    true, target, step = plant(0.3, 0.0), 0.5, 5e-3
    kf = SensorKalmanFilter(true, target)
    up = SensorKalmanFilter(true.replace(payload_mass=true.payload_mass + step), target)
    sensitivity = PayloadIdentifyingFilter(None, target).static_sensitivity(true.payload_mass, 0.0)[None, :]

    class Carried:  # the filter of the true payload, carrying [information, ψ, filter state]
        def initial_state(self, theta0, readings):
            return np.concatenate([[[0.0]], sensitivity, kf.initial_state(theta0)], axis=1)

        def update(self, state, torque, readings):
            new, _, psi, _, info = kf.correct_payload(state[:, 7:], torque, readings, state[:, 1:7], up, step)
            return np.concatenate([state[:, :1] + info, psi, new], axis=1)

    class Fixed:  # the filter of one payload, carrying [its predicted strain, filter state]
        def __init__(self, f):
            self.f = f

        def initial_state(self, theta0, readings):
            return np.concatenate([[[0.0]], self.f.initial_state(theta0)], axis=1)

        def update(self, state, torque, readings):
            x, history = self.f._predict(state[:, 1:], torque)
            new, _ = self.f.correct(state[:, 1:], torque, readings)
            return np.concatenate([self.f.measure(x, history[:, 0])[:, 1:2], new], axis=1)

    record = _oracle_move(true, target, 0, [Carried(), Fixed(kf), Fixed(up)])
    information = 0.0
    for carried, low, high in record:
        difference = (high[0, 1:7] - low[0, 1:7]) / step
        assert np.max(np.abs(carried[0, 1:7] - difference)) <= 0.02 * np.max(np.abs(difference))
        information += ((high[0, 0] - low[0, 0]) / step) ** 2 / kf.innovation_cov[1, 1]
    assert record[-1][0][0, 0] == pytest.approx(information, rel=0.02)


def test_every_reading_refines_the_payload():
    """The 0.3-ratio link (0.434 kg payload) moved from 0 to 0.5 rad by its own LQR, on 5 reset seeds: the first
    reading alone leaves the payload up to 6 g off (its σ: 3.6 g); refined by every reading for 1 s it is within 2 g
    on every seed. The information I has grown twentyfold by the end of the move (0.3 s), and to σ = 1/√I < 0.6 g
    by the end. Without refining, m̂_p stays the first reading's."""
    from agents.payload_report import plant
    from flexlink_gym.estimation import PayloadIdentifyingFilter

    true, target = plant(0.3, 0.0), 0.5
    refined = PayloadIdentifyingFilter(None, target, refine_payload=True)
    once = PayloadIdentifyingFilter(None, target)
    first_information = refined.initial_state([0.0], np.array([[0.0, refined.static_strain(0.4, 0.0)]]))[0, 1]
    first_errors, errors = [], []
    for seed in range(5):
        record = _oracle_move(true, target, seed, [refined, once])
        (state, fixed), (after_move, _) = record[-1], record[59]
        first_errors.append(fixed[0, 0] - true.payload_mass)
        errors.append(state[0, 0] - true.payload_mass)
        assert after_move[0, 1] > 20 * first_information and 1.0 / np.sqrt(state[0, 1]) < 0.6e-3
        assert fixed[0, 0] == record[0][1][0, 0]
    assert np.max(np.abs(errors)) < 2e-3 < np.max(np.abs(first_errors))


def test_prepare_builds_every_gain_cell_of_a_payload_range_ahead():
    """`prepare(0, 0.05)` builds the gains of the six 10 g cells 0, 0.01, .., 0.05 kg (the payload 0's is built with
    the filter), after which a payload in that range builds none; a second call builds nothing; a reversed range
    is refused."""
    from flexlink_gym.estimation import PayloadIdentifyingFilter

    kf = PayloadIdentifyingFilter(None, 0.3, refine_payload=True)
    assert sorted(kf._filters) == [0.0] and kf.prepare(0.0, 0.05) == 5
    assert sorted(kf._filters) == pytest.approx([0.0, 0.01, 0.02, 0.03, 0.04, 0.05])
    kf.on_payload([0.033, 0.047])
    assert len(kf._filters) == 6 and kf.prepare(0.0, 0.05) == 0
    with pytest.raises(ValueError, match="high=0.01 is invalid"):
        kf.prepare(0.02, 0.01)


def test_a_payload_range_builds_the_gains_before_the_move_and_changes_no_torque():
    """With `payload_range` (0, 0.1) kg, `prepare(target)` makes the target's identifying filter with the gains of all
    eleven 10 g cells, and the move on a 50 g payload builds no more; its torques equal, bit for bit, those of the
    same policy whose gains are built as the estimate reaches them."""
    from flexlink_gym import LinkParams

    plant = LinkParams().replace(payload_mass=0.05)
    kwargs = {"identify_payload": True, "refine_payload": True}
    ahead = EstimatedStatePolicy(LQRPolicy(), **kwargs, payload_range=(0.0, 0.1))
    key = float(np.float32(SHORT.target))  # the target as the float32 observation carries it
    ahead.prepare(SHORT.target)
    assert list(ahead._filters) == [key]
    cells = ahead.kalman_filter(key)._filters
    assert sorted(cells) == pytest.approx(np.linspace(0.0, 0.1, 11).tolist())
    lazy = EstimatedStatePolicy(LQRPolicy(), **kwargs)
    run, lazy_run = rollout(ahead, SHORT, SENSORS, plant, seed=2), rollout(lazy, SHORT, SENSORS, plant, seed=2)
    assert len(ahead._filters) == 1 and len(cells) == 11
    assert len(lazy._filters[key]._filters) < 11  # built as the estimate reached them
    assert np.array_equal(run.torque, lazy_run.torque)
    with pytest.raises(ValueError, match="payload_range=.* is invalid without identify_payload"):
        EstimatedStatePolicy(LQRPolicy(), payload_range=(0.0, 0.1))
    with pytest.raises(ValueError, match=r"payload_range\[1\]=0.1 is invalid"):
        EstimatedStatePolicy(LQRPolicy(), **kwargs, payload_range=(0.2, 0.1))
    with pytest.raises(ValueError, match="expected \\(low, high\\)"):
        EstimatedStatePolicy(LQRPolicy(), **kwargs, payload_range=0.1)


def test_bad_identification_settings_are_refused():
    from flexlink_gym.estimation import PayloadIdentifyingFilter

    with pytest.raises(ValueError, match="max_payload=0.0 is invalid"):
        PayloadIdentifyingFilter(None, 0.3, max_payload=0.0)
    with pytest.raises(ValueError, match="readings=None is invalid"):
        PayloadIdentifyingFilter(None, 0.3).initial_state([0.0])
    with pytest.raises(ValueError, match="refine_payload=1 is invalid"):
        PayloadIdentifyingFilter(None, 0.3, refine_payload=1)
    with pytest.raises(ValueError, match="refine_payload=True is invalid without identify_payload"):
        EstimatedStatePolicy(LQRPolicy(), refine_payload=True)
    with pytest.raises(ValueError, match="refine_payload='yes' is invalid: expected True or False"):
        EstimatedStatePolicy(LQRPolicy(), identify_payload=True, refine_payload="yes")
    with pytest.raises(ValueError, match="identify_payload='yes' is invalid"):
        EstimatedStatePolicy(LQRPolicy(), identify_payload="yes")


def test_on_estimate_rows_on_one_payload_point():
    """payload_report's rows for a full-state policy (here the LQR): ppo_kf_true is built on the point's own plant
    and equals EstimatedStatePolicy(params=that plant) run directly; ppo_kf (a bank over the damping, the payload
    refined by every reading), ppo_kf_once (the same bank, the payload identified once: to 10 g) and ppo_kf_fixed
    (one assumed damping, refined) identify the payload and then drive the LQR as the true plant's filter does.
    Refined, the payload is within 2 g at the end."""
    from agents import payload_report as pr
    from agents.baselines import AdaptiveLQRPolicy, LQIPolicy

    params = pr.plant(0.3, 0.01)
    rows = pr.estimated_rows(LQRPolicy())
    policies = {"lqr": LQRPolicy(), "lqi": LQIPolicy(), "adaptive_lqr": AdaptiveLQRPolicy()}
    got = pr.evaluate_point(params, SHORT, policies, rows)
    direct = rollout(EstimatedStatePolicy(LQRPolicy(), params=params), SHORT, SENSORS, params).metrics
    assert got["ppo_kf_true"] == dict(direct)  # no payload estimate: it knows the payload
    assert "| payload estimate error at the end [g] |" in pr.table([{"payload_ratio": 0.3, "damping_ratio": 0.01,
                                                                       "manoeuvre": "short", "controllers": got}])
    nominal = rollout(EstimatedStatePolicy(LQRPolicy()), SHORT, SENSORS, params).metrics
    assert got["ppo_kf_nominal"] == dict(nominal) and nominal != dict(direct)
    assert rows["ppo_kf"].damping_ratios == rows["ppo_kf_once"].damping_ratios == pr.FILTER_BANK
    assert rows["ppo_kf_fixed"].damping_ratios is None
    assert rows["ppo_kf"].refine_payload and rows["ppo_kf_fixed"].refine_payload
    assert not rows["ppo_kf_once"].refine_payload
    kf = rows["ppo_kf_once"].kalman_filter(float(np.float32(SHORT.target)))
    identified = [m for m in kf._filters if m != 0.0]  # the gains of payload 0 are built with the identifier
    once = got["ppo_kf_once"]["final_estimate"]  # the first reading's payload throughout
    assert len(identified) == 1 and abs(identified[0] - once) <= 0.005 and abs(once - params.payload_mass) < 0.01
    for name in ("ppo_kf", "ppo_kf_fixed"):  # the row's payload estimate at the last step [kg]
        assert got[name]["final_estimate"] == pytest.approx(params.payload_mass, abs=2e-3)
    for name in ("ppo_kf", "ppo_kf_once", "ppo_kf_fixed"):
        # the nominal LQR misses the target under the payload either way (~90 mrad): the same miss to 1 %
        assert got[name]["final_angle_error"] == pytest.approx(got["ppo_kf_true"]["final_angle_error"], rel=0.01)


def test_on_estimate_reports_the_rms_error_of_the_state_estimate():
    """payload_report's `estimate_rms_error` of ppo_kf, here the shipped payload run (a policy with memory, so its
    recurrent state is the pair (filter state, history)), is the RMS over the episode of the filter's estimate
    after each observation against info["state"] of that observation, stepped by hand. θ's error stays within
    one count of the 8192-count encoder (0.77 mrad)."""
    import gymnasium as gym

    from agents import payload_report as pr
    from agents.baselines import AdaptiveLQRPolicy, LQIPolicy
    from agents.policy import load_policy
    from agents.rollout import eval_env_kwargs

    params = pr.plant(0.3, 0.0)
    full_state = load_policy(ROOT / "agents" / "pretrained_payload", sensors={}).policy
    policies = {"lqr": LQRPolicy(), "lqi": LQIPolicy(), "adaptive_lqr": AdaptiveLQRPolicy()}
    got = pr.evaluate_point(params, SHORT, policies, {"ppo_kf": pr.estimated_rows(full_state)["ppo_kf"]})["ppo_kf"]

    policy = pr.estimated_rows(full_state)["ppo_kf"]
    assert policy.has_memory
    env = gym.make("FlexLink-v0", **eval_env_kwargs(policy.env_kwargs, SHORT, params))
    obs, info = env.reset(seed=0, options={"theta0": SHORT.theta0, "target": SHORT.target})
    state, start, done, err = None, True, False, []
    while not done:
        action, state = policy.predict(obs, state=state, episode_start=np.array([start]))
        kf = policy.kalman_filter(float(obs[policy.layout.target]))
        err.append(kf.estimate(np.asarray(state[0]))[0] - info["state"])
        start = False
        obs, _, terminated, truncated, info = env.step(np.asarray(action, np.float32).reshape(1))
        done = terminated or truncated
    err = np.array(err)
    assert err.shape == (60, 6)
    assert got["estimate_rms_error"] == pytest.approx(np.sqrt(np.mean(err**2, axis=0)).tolist(), rel=1e-12)
    assert 0 < got["estimate_rms_error"][0] < 2 * np.pi / 8192


def test_the_filter_damping_tuning_counts_the_cases_meeting_the_targets():
    """The nominal LQR, on the true state and on the identified plant's estimate, misses the 2 mrad target at every
    tuning case (its gain knows no payload), so it counts 0 of 12 both ways; a sensor run is refused by the CLI."""
    from agents import payload_report as pr

    lines = []
    assert pr.tune_filter_damping([LQRPolicy()], dampings=(0.015,), log=lines.append) == {None: [0], 0.015: [0]}
    assert lines == ["  on the true state: 0/12 cases meet the targets (0 by run)",
                     "  filter damping 0.015: 0/12 cases meet the targets (0 by run)"]
    with pytest.raises(SystemExit):
        pr.main(["--tune-filter", str(ROOT / "agents" / "pretrained_sensors")])
    with pytest.raises(SystemExit):
        pr.main(["--reset-seeds", "1"])
    lines.clear()
    assert pr.tune_filter_damping([LQRPolicy()], dampings=(pr.FILTER_BANK,), refine_payload=False, true_state=False,
                                  reset_seeds=(0, 1), log=lines.append) == {pr.FILTER_BANK: [0]}
    assert lines == ["  a bank of filters at damping (0.0, 0.01, 0.02, 0.03), the payload identified once: 0/24 cases "
                     "meet the targets (0 by run)"]


def test_the_table_runs_the_estimate_of_every_lqg_variant():
    """`learned_rows(variants=True)`: ppo_kf on the default sensors, one row per further lqg variant with that
    variant's sensors in both its filter and its env, and ppo_state on the state; the noise draws run ppo_kf alone."""
    rows = sensor_report.learned_rows(estimated=EstimatedStatePolicy(LQRPolicy()), variants=True)
    assert list(rows) == ["ppo_kf", "ppo_kf_accelerometer", "ppo_kf_4096_counts", "ppo_kf_delay_1", "ppo_state"]
    policy, kwargs = rows["ppo_kf_delay_1"]
    assert policy.sensors.delay_steps == 1 and kwargs["sensors"]["delay_steps"] == 1 and kwargs["observation"] == "sensors"
    assert rows["ppo_state"][1] == {} and set(sensor_report.learned_rows(estimated=policy)) == {"ppo_kf", "ppo_state"}
    m = rollout(policy, SHORT, kwargs).metrics
    assert m == rollout(LQGPolicy(sensors={"delay_steps": 1}), SHORT, kwargs).metrics  # the LQR on it is lqg_delay_1


def test_the_shipped_payload_policy_runs_from_the_sensors_with_the_payload_identified():
    """agents/pretrained_payload on the identifying filter's estimate (default sensors, reset seed 0) at the grid
    point m_p/m 0.3, ξ 0.01: it settles within 2 mrad and 1 mm, ahead of lqi and adaptive_lqr on settling and
    residual, as the README's payload-from-sensors table says for seed 4; on the nominal filter it does not settle."""
    from agents import payload_report as pr
    from agents.baselines import AdaptiveLQRPolicy, LQIPolicy
    from agents.policy import load_policy

    rows = pr.estimated_rows(load_policy(ROOT / "agents" / "pretrained_payload", sensors={}).policy)
    policies = {"lqr": LQRPolicy(), "lqi": LQIPolicy(), "adaptive_lqr": AdaptiveLQRPolicy()}
    learned = {k: rows[k] for k in ("ppo_kf", "ppo_kf_nominal")}
    got = pr.evaluate_point(pr.plant(0.3, 0.01), PAPER_MANOEUVRE, policies, learned)
    kf = got["ppo_kf"]
    assert kf["settling_time"] is not None and kf["final_angle_error"] <= 2e-3 and kf["residual_tip_amplitude"] <= 1e-3
    for rival in ("lqi", "adaptive_lqr"):
        assert kf["settling_time"] < got[rival]["settling_time"]
        assert kf["residual_tip_amplitude"] < got[rival]["residual_tip_amplitude"]
    assert got["ppo_kf_nominal"]["settling_time"] is None


# ---------------------------------------------------------------------------------------------
# the damping weighed by a bank of filters (multiple-model estimation)

class StateRecorder:
    """Passes predict() through and keeps the recurrent state after each observation."""

    def __init__(self, policy):
        self.policy, self.states, self.env_kwargs = policy, [], policy.env_kwargs

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        action, state = self.policy.predict(obs, state, episode_start, deterministic)
        self.states.append(np.array(state))
        return action, state


def _estimation_run(true_damping: float, assumed_damping: float = 0.015, damping_ratios=None):
    """The LQR on the identifying filter (assuming `assumed_damping`, or weighing `damping_ratios`), on the paper
    manoeuvre of the 0.3-payload plant with `true_damping`, reset seed 0: (the filter about the target, its
    states after each observation, the RMS error of its hub rate estimate [rad/s])."""
    from agents import payload_report as pr

    policy = EstimatedStatePolicy(LQRPolicy(), params=pr.plant(0.0, assumed_damping), identify_payload=True,
                                  damping_ratios=damping_ratios)
    rec = StateRecorder(policy)
    run = rollout(rec, PAPER_MANOEUVRE, policy.env_kwargs, pr.plant(0.3, true_damping), seed=0)
    kf = policy.kalman_filter(PAPER_MANOEUVRE.target)
    rate = ObservationLayout(2).theta_dot
    x_hat = np.concatenate([kf.estimate(s) for s in rec.states])
    return kf, rec.states, float(np.sqrt(np.mean((x_hat[:, rate] - run.state[:-1, rate]) ** 2)))


@pytest.mark.parametrize("true_damping, right", [(0.0, 0), (0.03, 1)])
def test_the_bank_weighs_the_true_damping_within_the_move(true_damping, right):
    """A bank of two models, ξ = 0 and 0.03, on a plant with one of them: the likelihood of the innovations puts
    more than 0.9 of the weight on the true model at every step from 0.1 s to 0.5 s of the move (the weights are
    a probability: each at least the floor 1e-3, summing to 1). Its hub rate estimate is then as good as the true
    model's own filter (RMS within 10 %), while the other model's filter errs by more than 10 %."""
    kf, states, rms_bank = _estimation_run(true_damping, damping_ratios=(0.0, 0.03))
    weights = np.concatenate([kf.filter_for(s[0, 0]).weights(s[:, 2 + kf.sensitivity_size:]) for s in states])
    assert np.all(weights[20:100, right] > 0.9)
    assert np.all(weights >= 1e-3 * (1 - 1e-12)) and np.allclose(weights.sum(axis=1), 1.0)
    rms_true = _estimation_run(true_damping, assumed_damping=true_damping)[2]
    rms_wrong = _estimation_run(true_damping, assumed_damping=0.03 - true_damping)[2]
    assert rms_bank <= 1.1 * rms_true and rms_wrong > 1.1 * rms_true


def test_the_bank_is_its_filters_weighed():
    """One update of a two-model bank: each model's rows step exactly as that model's SensorKalmanFilter alone,
    the weights are the floor 1e-3 plus (1 − 2e-3) × the posterior (the prior weights times each innovation's
    Gaussian likelihood exp(−½(νᵀΣ⁻¹ν + log det Σ)), normalised), and the estimate is the weighted mean of the two filters' estimates."""
    from flexlink_gym.estimation import MultipleModelFilter, SensorKalmanFilter
    from agents import payload_report as pr

    bank = MultipleModelFilter(pr.plant(0.2, 0.0), 0.3, (0.0, 0.03))
    state = bank.initial_state([0.0, 0.1])
    assert state.shape == (2, bank.memory_size) and bank.memory_size == 2 * (1 + 6)
    torque, readings = np.array([4.0, 6.0]), np.array([[0.001, -3e-4], [0.102, -2e-4]])
    new = bank.update(state, torque, readings)
    log_w = np.log([0.5, 0.5]) * np.ones((2, 1))
    for j, xi in enumerate((0.0, 0.03)):
        alone = SensorKalmanFilter(pr.plant(0.2, xi), 0.3)
        step, nu = alone.correct(state[:, 2 + 6 * j:2 + 6 * (j + 1)], torque, readings)
        assert np.array_equal(new[:, 2 + 6 * j:2 + 6 * (j + 1)], step)
        inv = np.linalg.inv(alone.innovation_cov)
        log_w[:, j] += -0.5 * (np.einsum("bi,ij,bj->b", nu, inv, nu) + np.linalg.slogdet(alone.innovation_cov)[1])
    w = np.exp(log_w - log_w.max(axis=1, keepdims=True))
    w = 1e-3 + (1 - 2e-3) * w / w.sum(axis=1, keepdims=True)
    assert bank.weights(new) == pytest.approx(w, rel=1e-9)
    mean = sum(w[:, j:j + 1] * bank.filters[j].estimate(new[:, 2 + 6 * j:2 + 6 * (j + 1)]) for j in range(2))
    assert bank.estimate(new) == pytest.approx(mean, rel=1e-12, abs=1e-15)


def test_bad_bank_settings_are_refused():
    from flexlink_gym.estimation import MultipleModelFilter

    with pytest.raises(ValueError, match="damping_ratios=.0.01,. is invalid"):
        MultipleModelFilter(None, 0.3, (0.01,))
    with pytest.raises(ValueError, match="damping_ratios=.0.01, 0.01. is invalid"):
        MultipleModelFilter(None, 0.3, (0.01, 0.01))
    with pytest.raises(ValueError, match="damping_ratios=-0.1 is invalid"):
        MultipleModelFilter(None, 0.3, (-0.1, 0.01))
    with pytest.raises(ValueError, match="floor=0.0 is invalid"):
        MultipleModelFilter(None, 0.3, (0.0, 0.01), floor=0.0)
    with pytest.raises(ValueError, match=r"floor=0.5 is invalid: expected a finite number in \(0(\.0)?, 0.5\)"):
        MultipleModelFilter(None, 0.3, (0.0, 0.01), floor=0.5)  # below 1/J
    with pytest.raises(ValueError, match="damping_ratios=.0.0, 0.01. is invalid without identify_payload=True"):
        EstimatedStatePolicy(LQRPolicy(), damping_ratios=(0.0, 0.01))


@pytest.mark.parametrize("ranges, identify, bank, damping", [
    ({}, False, None, None),
    ({"payload_mass_range": [0.0, 0.0], "damping_ratio_range": [0.0, 0.03]}, False, None, None),
    ({"payload_mass_range": [0.0, 0.5]}, True, None, None),
    ({"payload_mass_range": [0.0, 0.5], "damping_ratio_range": [0.01, 0.01]}, True, None, 0.01),
    ({"payload_mass_range": [0.1, 0.5], "damping_ratio_range": [0.0, 0.06]}, True, (0.0, 0.02, 0.04, 0.06), None),
])
def test_a_run_gets_the_filter_its_training_calls_for(ranges, identify, bank, damping):
    """`EstimatedStatePolicy.for_run` reads the run's training ranges: no payload randomised, lqg's filter of the run's
    link; a payload, identified and refined at rest, with one damping assumed (a fixed range) or a bank of four over
    its range."""
    from flexlink_gym import LinkParams

    inner = Recorder(False)
    inner.env_kwargs = {"params": {"length": 0.9}, **ranges}
    policy = EstimatedStatePolicy.for_run(inner, sensors={})
    assert policy.identify_payload == identify and policy.refine_payload == identify and policy.damping_ratios == bank
    assert policy.params.length == 0.9
    assert policy.payload_range == ((min(ranges["payload_mass_range"]), max(ranges["payload_mass_range"])) if identify
                                    else None)
    if damping is not None:
        assert policy.params.damping_ratio == damping
    else:
        assert policy.params.damping_ratio == LinkParams().damping_ratio


def test_the_estimation_bench_times_every_estimator_on_one_recorded_episode():
    """`python -m flexlink_gym.bench --estimation`: the recorded episode is the paper manoeuvre's 200 steps under
    the plant's LQR (the payload plant's LQR settles it: the last torque holds the link near 0.5 rad against the
    payload's weight), and the table has one row of five positive timings per estimator."""
    from flexlink_gym import bench
    from flexlink_gym.physics.params import LinkParams

    true = LinkParams().replace(payload_mass=0.3 * LinkParams().link_mass, damping_ratio=0.01)
    theta0, steps, first = bench._recorded_episode(true, PAPER_MANOEUVRE)
    assert len(steps) == 200 and theta0.tolist() == [PAPER_MANOEUVRE.theta0] and first.shape == (1, 2)
    assert abs(steps[-1][1][0, 0] - PAPER_MANOEUVRE.target) < 2e-3  # the encoder reads the target
    lines = bench.estimation_rows(repeats=1)
    rows = [line for line in lines if line.startswith("| ") and not line.startswith("| estimator")]
    assert len(rows) == 6 and "built ahead" in rows[-1]
    for row in rows:
        values = [float(v.replace(",", "")) for v in row.strip("|").split("|")[1:]]
        assert len(values) == 5 and all(v > 0 for v in values)
