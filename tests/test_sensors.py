"""The sensor observation of FlexLink-v0: strain against the static cantilever, the encoder's step,
the accelerometer's reading, noise statistics, delay, determinism, single == vector env, check_env."""

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import flexlink_gym  # noqa: F401
from flexlink_gym import FlexibleLink, LinkParams
from flexlink_gym.physics import core
from flexlink_gym.sensors import STANDARD_GRAVITY, SensorLayout, SensorSettings, strip_thickness
from flexlink_gym.task import FlexLinkTask, ObservationLayout

SIM_DT = 5e-4  # [s]: RK4-stable for 6 modes
EXACT_STRAIN = {"strain_noise_std": 0.0, "adc_bits": 32}  # no noise, an ADC step of 1.4e-12: the model alone


def _strain_of_state(x, params, **settings):
    """The root_strain entry the task kernel gives for state x (no torque), through FlexLinkTask.score."""
    task = FlexLinkTask(params=params, sim_dt=SIM_DT, observation="sensors", sensors={**EXACT_STRAIN, **settings})
    batch = task.episode(0.0, 0.0)
    return float(task.score(batch, x, 0.0).observation[task.obs_index.root_strain]), task


def test_strip_thickness_of_table_1_is_3_2_mm():
    p = LinkParams()
    assert strip_thickness(p.area, p.area_moment) == pytest.approx(3.2e-3, rel=1e-3)


@pytest.mark.parametrize("n_modes, truncation", [(2, 0.035), (6, 0.004)])
def test_root_strain_of_static_cantilever_under_gravity(n_modes, truncation):
    """Held at θ = 0 the link is a cantilever under its weight: root moment ρAgL²/2 (hogging), so
    ε = −ρAgL²/2 · h/(2EI) (2.09e-4 for Table 1). The assumed modes reach it to their truncation
    error: 3.0 % with 2 modes, 0.36 % with 6 (the curvature at the clamp converges slowest)."""
    p = LinkParams(n_modes=n_modes)
    env = gym.make("FlexLink-v0", params=p, sim_dt=SIM_DT, observation="sensors", sensors=EXACT_STRAIN)
    obs, _ = env.reset(seed=0, options={"theta0": 0.0, "target": 0.3})
    h = strip_thickness(p.area, p.area_moment)
    exact = -p.mass_per_length * p.gravity * p.length**2 / 2 * h / (2 * p.flexural_rigidity)
    strain = float(obs[env.unwrapped.task.obs_index.root_strain])
    assert exact == pytest.approx(-2.092e-4, rel=1e-3)
    assert abs(strain / exact - 1) < truncation
    # at hub angle θ0 the sag, hence the strain, scales with cos θ0
    obs, _ = env.reset(seed=0, options={"theta0": 1.0, "target": 0.3})
    assert float(obs[env.unwrapped.task.obs_index.root_strain]) == pytest.approx(strain * math.cos(1.0), rel=1e-6)


@pytest.mark.parametrize("n_modes, truncation", [(2, 0.05), (6, 0.006)])
def test_root_strain_of_cantilever_under_tip_load(n_modes, truncation):
    """A tip load P on the clamped link (no gravity) gives the root moment P·L, ε = P·L·h/(2EI)
    (2.95e-5 per newton for Table 1); the modal static deflection is q = K⁻¹ψ(L)P. Truncation error
    4.4 % with 2 modes, 0.55 % with 6."""
    p = LinkParams(n_modes=n_modes, gravity=0.0)
    link = FlexibleLink(p)
    load = 3.0  # [N]
    x = np.zeros(2 + 2 * n_modes)
    x[1:n_modes + 1] = np.linalg.solve(link.model.K, link.model.tip * load)
    strain, _ = _strain_of_state(x, p)
    exact = load * p.length * strip_thickness(p.area, p.area_moment) / (2 * p.flexural_rigidity)
    assert abs(strain / exact - 1) < truncation


def test_gauge_position_moves_the_reading_to_the_local_moment():
    """At x_g the tip-load moment is P(L − x_g): halfway out the strain halves (6 modes, 1 %)."""
    p = LinkParams(n_modes=6, gravity=0.0)
    link = FlexibleLink(p)
    x = np.zeros(14)
    x[1:7] = np.linalg.solve(link.model.K, link.model.tip * 1.0)
    root, _ = _strain_of_state(x, p)
    half, _ = _strain_of_state(x, p, gauge_position=p.length / 2)
    assert half / root == pytest.approx(0.5, abs=0.01)


@pytest.mark.parametrize("counts", [4096, 8192])
def test_encoder_reads_whole_counts(counts):
    """θ_e = q·round(θ/q), q = 2π/counts: 1.534 mrad at 4096 counts, 0.767 mrad at 8192."""
    q = 2 * math.pi / counts
    task = FlexLinkTask(observation="sensors", sensors={"encoder_counts": counts})
    batch = task.episode(0.0, 0.0)
    centre = q * round(0.3 / q)  # a whole count near 0.3 rad
    angles = (centre, centre + 0.49 * q, centre + 0.51 * q, -0.2)
    readings = []
    for theta in angles:
        x = FlexibleLink().static_state(theta)
        batch.ep[0, 1] = theta  # θ0 of the episode: keep the spin check quiet
        readings.append(float(task.score(batch, x, 0.0).observation[task.obs_index.encoder_angle]))
    for theta, r in zip(angles, readings):
        assert abs(r - theta) <= 0.5 * q * (1 + 1e-6)
        assert abs(r / q - round(r / q)) < 1e-3  # a whole count (float32 observation)
    assert readings[1] == readings[0] and readings[2] - readings[0] == pytest.approx(q, rel=1e-4)


def test_accelerometer_reads_gravity_at_rest_and_the_tip_acceleration_in_motion():
    """At rest at θ0 the tip normal is tilted by θ0 + φ_s (static tip slope): reading g cos(θ0 + φ_s).
    In motion: −sin φ_t f_x + cos φ_t f_y of the tip point's specific force, with θ̈ and ä from
    `core.derivative` (the rigid-body kinematics of a point (L, w_L) in the rotating hub frame)."""
    settings = {"accelerometer": True, "accelerometer_noise_density": 0.0, "accelerometer_resolution": 0.0}
    env = gym.make("FlexLink-v0", observation="sensors", sensors=settings)
    lay = env.unwrapped.task.obs_index
    link = env.unwrapped.task.link
    obs, info = env.reset(seed=0, options={"theta0": 0.4, "target": 0.0})
    slope = float(link.tip_slope(info["state"]))
    g = link.params.gravity
    assert obs[lay.tip_acceleration] == pytest.approx(g * math.cos(0.4 + slope), rel=1e-6)
    for _ in range(5):
        obs, _, _, _, info = env.step(np.array([-30.0], np.float32))
    x, n = info["state"], link.n
    dx = core.derivative(x, -30.0, link.coef)
    th, thd, thdd = x[0], x[n + 1], dx[n + 1]
    tip = link.model.tip
    w, wd, wdd, phi = tip @ x[1:n + 1], tip @ x[n + 2:], tip @ dx[n + 2:], link.model.tip_slope @ x[1:n + 1]
    L = link.params.length
    f_x = -thd**2 * L - 2 * thd * wd - thdd * w + g * math.sin(th)
    f_y = wdd + thdd * L - thd**2 * w + g * math.cos(th)
    expected = -math.sin(phi) * f_x + math.cos(phi) * f_y
    assert abs(expected - g) > 5.0  # the move is felt
    assert obs[lay.tip_acceleration] == pytest.approx(expected, rel=1e-5)


def test_noise_statistics_over_many_draws():
    """Strain noise N(bias, σ_ε²) and accelerometer noise N(0, σ_a²), σ_a = density·sqrt(1/(2·dt)):
    4000 sub-envs at rest; mean within 4 standard errors, std within 5 % (its standard error ~1.1 %)."""
    N, sigma, bias, density = 4000, 2e-5, 1e-4, 2e-3
    settings = {"strain_noise_std": sigma, "strain_bias": bias, "accelerometer": True,
                "accelerometer_noise_density": density, "accelerometer_resolution": 0.0}
    venv = gym.make_vec("FlexLink-v0", num_envs=N, vectorization_mode="vector_entry_point", observation="sensors",
                        sensors=settings)
    obs, _ = venv.reset(seed=3, options={"theta0": 0.0, "target": 0.0})
    quiet = gym.make("FlexLink-v0", observation="sensors", sensors={**settings, "strain_noise_std": 0.0,
                                                                     "accelerometer_noise_density": 0.0, "adc_bits": 32})
    clean, _ = quiet.reset(seed=0, options={"theta0": 0.0, "target": 0.0})
    lay = SensorLayout(accelerometer=True)
    strain = obs[:, lay.root_strain].astype(float) - (clean[lay.root_strain] - bias)
    acc = obs[:, lay.tip_acceleration].astype(float) - clean[lay.tip_acceleration]
    sigma_a = density * math.sqrt(0.5 / 0.005)
    for values, mean, std in ((strain, bias, sigma), (acc, 0.0, sigma_a)):
        assert abs(values.mean() - mean) < 4 * std / math.sqrt(N)
        assert values.std() == pytest.approx(std, rel=0.05)
    # every step draws anew: a second step's noise is uncorrelated with the first
    obs2, *_ = venv.step(np.full((N, 1), FlexibleLink().holding_torque(0.0), np.float32))
    corr = np.corrcoef(strain, obs2[:, lay.root_strain].astype(float))[0, 1]
    assert abs(corr) < 4 / math.sqrt(N)


def test_adc_quantises_and_saturates():
    """The ADC's step is 2·full_scale/2^bits; beyond full scale the reading saturates."""
    settings = {"strain_noise_std": 0.0, "adc_bits": 8, "strain_full_scale": 1e-3}
    step = 2e-3 / 256
    env = gym.make("FlexLink-v0", observation="sensors", sensors=settings)
    obs, _ = env.reset(seed=0, options={"theta0": 0.0, "target": 0.0})
    s = float(obs[env.unwrapped.task.obs_index.root_strain])
    assert s / step == pytest.approx(round(s / step), abs=1e-4)
    assert abs(s - (-2.028e-4)) <= step / 2 + 1e-6  # the 2-mode static strain, to half a step
    p = LinkParams(gravity=0.0)
    x = np.zeros(6)
    x[1:3] = np.linalg.solve(FlexibleLink(p).model.K, FlexibleLink(p).model.tip * 1000.0)  # far beyond full scale
    big, _ = _strain_of_state(x, p, adc_bits=8, strain_full_scale=1e-3)
    assert big == pytest.approx(127 * step, rel=1e-6)


def test_delay_shows_the_readings_of_d_steps_ago():
    acts = np.linspace(-20, 30, 12).astype(np.float32)
    runs = {}
    for d in (0, 3):
        env = gym.make("FlexLink-v0", observation="sensors", sensors={"delay_steps": d, "strain_noise_std": 0.0,
                                                                      "accelerometer": True,
                                                                      "accelerometer_noise_density": 0.0})
        obs, _ = env.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
        seq = [obs]
        for a in acts:
            seq.append(env.step(np.array([a]))[0])
        runs[d] = np.array(seq)
    lay = SensorLayout(accelerometer=True)
    readings = slice(0, 3)
    np.testing.assert_array_equal(runs[3][3:, readings], runs[0][:-3, readings])
    np.testing.assert_array_equal(runs[3][:4, readings], np.repeat(runs[0][:1, readings], 4, axis=0))
    np.testing.assert_array_equal(runs[3][:, lay.time], runs[0][:, lay.time])  # task features are not delayed
    np.testing.assert_array_equal(runs[3][:, lay.previous_torque], runs[0][:, lay.previous_torque])


def _sensor_kwargs():
    return {"observation": "sensors", "episode_duration": 0.05,
            "sensors": {"accelerometer": True, "delay_steps": 2, "strain_noise_std": 3e-6}}


def test_seeded_runs_repeat_bit_for_bit():
    def run(seed):
        env = gym.make("FlexLink-v0", **_sensor_kwargs())
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for k in range(25):
            obs, r, te, tr, info = env.step(np.array([10.0 * math.sin(k)], np.float32))
            out.append(obs)
            if te or tr:
                out.append(env.reset()[0])
        return np.array(out)

    np.testing.assert_array_equal(run(5), run(5))
    assert not np.array_equal(run(5), run(6))


def test_vector_env_of_one_equals_single_env_across_autoresets():
    kw = _sensor_kwargs()
    single = gym.make("FlexLink-v0", **kw)
    venv = gym.make_vec("FlexLink-v0", num_envs=1, vectorization_mode="vector_entry_point", **kw)
    obs_s, info_s = single.reset(seed=11)
    obs_v, info_v = venv.reset(seed=11)
    np.testing.assert_array_equal(obs_v[0], obs_s)
    acts = np.random.default_rng(0).uniform(-30, 30, (30, 1, 1)).astype(np.float32)
    done = False
    for k in range(30):
        obs_v, r_v, te_v, tr_v, info_v = venv.step(acts[k])
        if done:  # NEXT_STEP: the vector env resets now, as the single env does here
            obs_s, info_s = single.reset()
            done = False
        else:
            obs_s, r_s, te_s, tr_s, info_s = single.step(acts[k, 0])
            assert r_v[0] == r_s and te_v[0] == te_s and tr_v[0] == tr_s
            np.testing.assert_array_equal(info_v["state"][0], info_s["state"])
            done = te_s or tr_s
        np.testing.assert_array_equal(obs_v[0], obs_s)


def test_check_env_with_the_sensor_layout():
    for settings in ({}, {"accelerometer": True, "delay_steps": 1}):
        check_env(gym.make("FlexLink-v0", observation="sensors", sensors=settings).unwrapped, skip_render_check=True)


def test_layouts_name_entries_and_info_keeps_the_true_state():
    env = gym.make("FlexLink-v0", observation="sensors", sensors={"accelerometer": True})
    lay = env.unwrapped.task.obs_index
    assert lay.names == ("encoder_angle", "root_strain", "tip_acceleration", "target", "theta0", "time",
                         "previous_torque")
    assert [lay.feature(k) for k in ("encoder_angle", "target", "previous_torque")] == [0, 3, 6]
    assert env.observation_space.shape == (7,) and SensorLayout().size == 6
    assert ObservationLayout(2).feature("target") == 6  # the state layout is unchanged
    obs, info = env.reset(seed=0, options={"theta0": 0.2, "target": 0.5})
    assert info["state"].shape == (6,) and info["state"][0] == 0.2
    assert obs[lay.target] == np.float32(0.5) and obs[lay.theta0] == np.float32(0.2)
    with pytest.raises(ValueError, match="'a_1' is not an entry"):
        lay.feature("a_1")


@pytest.mark.parametrize("kwargs, match", [
    ({"observation": "camera"}, "observation='camera' is invalid"),
    ({"sensors": {"encoder_counts": 4096}}, "need observation='sensors'"),
    ({"observation": "sensors", "sensors": {"encoder_counts": 2}}, r"encoder_counts'\]=2 is invalid.*4\.\.2147483648"),
    ({"observation": "sensors", "sensors": {"gauge_position": 0.762}}, r"gauge_position'\]=0.762 is invalid.*0, 0.762"),
    ({"observation": "sensors", "sensors": {"adc_bits": 1}}, r"adc_bits'\]=1 is invalid"),
    ({"observation": "sensors", "sensors": {"strain_noise_std": float("nan")}}, r"strain_noise_std'\]=nan"),
    ({"observation": "sensors", "sensors": {"strain_bias": 5e-3}}, r"strain_bias'\]=0.005 is invalid"),
    ({"observation": "sensors", "sensors": {"accelerometer": 1}}, r"accelerometer'\]=1 is invalid"),
    ({"observation": "sensors", "sensors": {"delay_steps": 200}}, r"delay_steps'\]=200 is invalid.*0\.\.199"),
    ({"observation": "sensors", "sensors": {"gain": 2}}, r"unknown setting\(s\) \['gain'\]"),
    ({"observation": "sensors", "obs_noise_std": 0.1}, "obs_noise_std=0.1 is invalid with observation='sensors'"),
])
def test_bad_sensor_settings_name_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make("FlexLink-v0", **kwargs)
    with pytest.raises(ValueError, match=match):
        gym.make_vec("FlexLink-v0", num_envs=2, vectorization_mode="vector_entry_point", **kwargs)


def test_settings_defaults_and_derived_steps():
    s = SensorSettings()
    assert s.encoder_counts == 8192 and s.adc_bits == 16 and s.gauge_position == 0.0 and not s.accelerometer
    assert s.encoder_step == pytest.approx(7.67e-4, rel=1e-3)
    assert s.strain_step == pytest.approx(6e-3 / 65536)
    assert s.accelerometer_noise_std(0.005) == pytest.approx(400e-6 * STANDARD_GRAVITY * 10.0)


@pytest.mark.parametrize("shapes", ["clamped-free", "clamped-mass"])
def test_randomised_payload_strain_matches_the_drawn_link(shapes):
    """With a payload range each episode's strain at rest is that of the link with the drawn payload
    (clamped-mass shapes change with the payload, so each row gets its own gauge gains)."""
    from flexlink_gym.sensors import strain_gains

    p = LinkParams(mode_shapes=shapes)
    venv = gym.make_vec("FlexLink-v0", num_envs=3, vectorization_mode="vector_entry_point", params=p,
                        payload_mass_range=(0.0, 0.6), observation="sensors", sensors=EXACT_STRAIN)
    obs, info = venv.reset(seed=1, options={"theta0": 0.2, "target": 0.0})
    for row in range(3):
        link = FlexibleLink(p.replace(payload_mass=float(info["payload_mass"][row])))
        expected = strain_gains(link, 0.0) @ (math.cos(0.2) * link.model.static_coordinates)
        assert obs[row, 1] == pytest.approx(expected, rel=1e-6)
    assert np.ptp(obs[:, 1]) > 1e-5  # the payloads differ, and so do the strains
