"""flexlink_gym.history: the stacked content after known steps, per-row reset semantics, single == vector, check_env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import flexlink_gym  # noqa: F401  (registers FlexLink-v0)
from flexlink_gym.history import HistoryObservation, VectorHistoryObservation

SHORT = {"episode_duration": 0.02}  # 4 control steps: autoresets within a short test
D = 10  # raw FlexLink-v0 observation of the 2-mode link


def make_vec(n, mode, **kw):
    return gym.make_vec("FlexLink-v0", num_envs=n, vectorization_mode="vector_entry_point", autoreset_mode=mode, **kw)


class NaiveHistory:
    """The documented layout, one row, from lists: the reference the buffers are held to."""

    def __init__(self, k):
        self.k = k

    def start(self, obs):
        self.obs, self.act = [np.asarray(obs, np.float32)] * self.k, [np.zeros(1, np.float32)] * self.k

    def push(self, obs, action):
        self.obs = self.obs[1:] + [np.asarray(obs, np.float32)]
        self.act = self.act[1:] + [np.asarray(action, np.float32).ravel()]

    def view(self):
        return np.concatenate(self.obs + self.act)


def test_stacked_content_after_known_steps():
    """k = 3: reset gives [o0, o0, o0 | 0, 0, 0]; then [o0, o0, o1 | 0, 0, a1], [o0, o1, o2 | 0, a1, a2], ..."""
    raw = gym.make("FlexLink-v0")
    env = HistoryObservation(gym.make("FlexLink-v0"), k=3)
    assert env.observation_space.shape == (3 * D + 3,)
    o0, _ = raw.reset(seed=3, options={"theta0": 0.0, "target": 0.5})
    h, _ = env.reset(seed=3, options={"theta0": 0.0, "target": 0.5})
    np.testing.assert_array_equal(h, np.concatenate([o0, o0, o0, np.zeros(3, np.float32)]))
    actions = [np.array([a], np.float32) for a in (10.0, -4.0, 7.5, 0.0)]
    seen = [o0]
    for i, a in enumerate(actions):
        seen.append(raw.step(a)[0])
        h = env.step(a)[0]
        obs_part = [seen[max(0, j)] for j in range(len(seen) - 3, len(seen))]
        act_part = [actions[j] if j >= 0 else np.zeros(1, np.float32) for j in range(i - 2, i + 1)]
        np.testing.assert_array_equal(h, np.concatenate(obs_part + act_part))
    assert h[-1] == 0.0 and h[-2] == 7.5 and h[-3] == -4.0  # the newest action is last


def test_observations_only_and_bounds_are_the_tiled_bounds():
    base = gym.make("FlexLink-v0")
    env = HistoryObservation(gym.make("FlexLink-v0"), k=2, actions=False)
    np.testing.assert_array_equal(env.observation_space.low, np.tile(base.observation_space.low, 2))
    np.testing.assert_array_equal(env.observation_space.high, np.tile(base.observation_space.high, 2))
    full = HistoryObservation(gym.make("FlexLink-v0"), k=2)
    np.testing.assert_array_equal(full.observation_space.high[-2:], [base.action_space.high[0]] * 2)


def test_history_passes_gymnasium_check_env():
    check_env(HistoryObservation(gym.make("FlexLink-v0"), k=4), skip_render_check=True)


@pytest.mark.parametrize("bad", [{"k": 0}, {"k": 2.0}, {"actions": "yes"}, {"first": 1}])
def test_bad_arguments_name_the_field(bad):
    name = next(iter(bad))
    with pytest.raises(ValueError, match=name):
        HistoryObservation(gym.make("FlexLink-v0"), **bad)


def test_rejects_a_non_box_observation_space():
    with pytest.raises(ValueError, match="observation_space"):
        HistoryObservation(gym.make("FrozenLake-v1"))


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_rows_restart_their_own_history_on_autoreset(mode):
    """Against the naive layout fed from the raw vector env's stream, row by row: a row that resets
    restarts from its reset observation (repeated, zero actions); the other rows keep theirs."""
    n, k = 3, 3
    raw, wrapped = make_vec(n, mode, **SHORT), VectorHistoryObservation(make_vec(n, mode, **SHORT), k=k)
    rng = np.random.default_rng(0)
    obs, _ = raw.reset(seed=5)
    h, _ = wrapped.reset(seed=5)
    ref = [NaiveHistory(k) for _ in range(n)]
    for i in range(n):
        ref[i].start(obs[i])
    np.testing.assert_array_equal(h, np.stack([r.view() for r in ref]))
    pending = np.zeros(n, bool)
    restarts = 0
    for step in range(13):
        actions = rng.uniform(-20, 20, (n, 1)).astype(np.float32)
        obs, _, term, trunc, info = raw.step(actions)
        h, _, _, _, winfo = wrapped.step(actions)
        done = term | trunc
        for i in range(n):
            if pending[i]:  # NEXT_STEP: this step was the reset
                ref[i].start(obs[i])
                restarts += 1
            elif mode == AutoresetMode.SAME_STEP and done[i]:
                ref[i].push(info["final_obs"][i], actions[i])
                np.testing.assert_array_equal(winfo["final_obs"][i], ref[i].view())
                ref[i].start(obs[i])
                restarts += 1
            else:
                ref[i].push(obs[i], actions[i])
        pending = done & (mode == AutoresetMode.NEXT_STEP)
        np.testing.assert_array_equal(h, np.stack([r.view() for r in ref]))
    # 13 steps of 4-step episodes: NEXT_STEP resets at steps 5 and 10, SAME_STEP restarts at steps 4, 8, 12
    assert restarts == (2 if mode == AutoresetMode.NEXT_STEP else 3) * n


def test_vector_reset_mask_restarts_only_those_rows():
    n, k = 3, 2
    wrapped = VectorHistoryObservation(make_vec(n, AutoresetMode.DISABLED), k=k)
    h0, _ = wrapped.reset(seed=1)
    h1 = wrapped.step(np.full((n, 1), 5.0, np.float32))[0]
    mask = np.array([False, True, False])
    h2, _ = wrapped.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(h2[~mask], h1[~mask])
    new = h2[1, k * D - D:k * D]  # the newest observation of the restarted row
    np.testing.assert_array_equal(h2[1], np.concatenate([new, new, np.zeros(k, np.float32)]))
    assert not np.array_equal(h2[1], h1[1])


def test_single_equals_vector_of_one_across_autoresets():
    """A vector env of one sub-env reproduces the single env (same seed), so the two forms must agree
    step for step; the single env is reset by hand where the vector env autoresets (NEXT_STEP)."""
    single = HistoryObservation(gym.make("FlexLink-v0", **SHORT), k=3)
    vector = VectorHistoryObservation(make_vec(1, AutoresetMode.NEXT_STEP, **SHORT), k=3)
    hs, _ = single.reset(seed=11)
    hv, _ = vector.reset(seed=11)
    np.testing.assert_array_equal(hv[0], hs)
    done = False
    for a in np.linspace(-15, 15, 11, dtype=np.float32):
        if done:
            (hs, _), done = single.reset(), False
        else:
            hs, _, term, trunc, _ = single.step(np.array([a]))
            done = term or trunc
        hv = vector.step(np.array([[a]]))[0]
        np.testing.assert_array_equal(hv[0], hs)


def test_history_passes_sb3_check_env():
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3_checker.check_env(HistoryObservation(gym.make("FlexLink-v0"), k=2), warn=False)


def test_the_first_observation_stays_ahead_of_the_history():
    """first=True, k = 2: every view is [o0 | o_{t−1}, o_t | a_{t−2}, a_{t−1}], o0 the episode's first observation for
    the whole episode, bounds one more copy of the observation's; check_env passes; an autoreset row of the vector
    form takes its new episode's first observation, and the single env equals the vector env of one."""
    raw = gym.make("FlexLink-v0")
    env = HistoryObservation(gym.make("FlexLink-v0"), k=2, first=True)
    assert env.observation_space.shape == (3 * D + 2,)
    np.testing.assert_array_equal(env.observation_space.low[:3 * D], np.tile(raw.observation_space.low, 3))
    o0, _ = raw.reset(seed=5, options={"theta0": 0.2, "target": -0.3})
    h, _ = env.reset(seed=5, options={"theta0": 0.2, "target": -0.3})
    np.testing.assert_array_equal(h, np.concatenate([o0, o0, o0, np.zeros(2, np.float32)]))
    prev, actions = o0, [np.array([a], np.float32) for a in (12.0, -3.0, 6.0)]
    for i, a in enumerate(actions):
        o = raw.step(a)[0]
        h = env.step(a)[0]
        before = actions[i - 1] if i else np.zeros(1, np.float32)
        np.testing.assert_array_equal(h, np.concatenate([o0, prev, o, before, a]))
        prev = o
    check_env(HistoryObservation(gym.make("FlexLink-v0"), k=3, first=True), skip_render_check=True)

    single = HistoryObservation(gym.make("FlexLink-v0", **SHORT), k=2, first=True)
    vector = VectorHistoryObservation(make_vec(1, AutoresetMode.NEXT_STEP, **SHORT), k=2, first=True)
    hs, _ = single.reset(seed=4)
    hv, _ = vector.reset(seed=4)
    np.testing.assert_array_equal(hv[0], hs)
    done, starts = False, 1
    for a in np.linspace(-15, 15, 11, dtype=np.float32):
        if done:
            (hs, _), done = single.reset(), False
            starts += 1
            np.testing.assert_array_equal(hs[:D], hs[D:2 * D])  # the new episode's first observation
        else:
            hs, _, term, trunc, _ = single.step(np.array([a]))
            done = term or trunc
        hv = vector.step(np.array([[a]]))[0]
        np.testing.assert_array_equal(hv[0], hs)
    assert starts >= 2


def test_the_buffer_loads_its_own_view():
    """`HistoryBuffer.load` inverts `view` (with and without the first observation), so a policy can keep its
    history as a plain state array."""
    from flexlink_gym.history import HistoryBuffer

    space = gym.make("FlexLink-v0").observation_space
    act_space = gym.make("FlexLink-v0").action_space
    rng = np.random.default_rng(0)
    for first in (False, True):
        a = HistoryBuffer(space, act_space, 3, 2, True, "test", first)
        a.start([0, 1], rng.normal(size=(2, D)))
        a.push([0, 1], rng.normal(size=(2, D)), rng.normal(size=(2, 1)))
        b = HistoryBuffer(space, act_space, 3, 2, True, "test", first)
        b.load(a.view())
        np.testing.assert_array_equal(b.view(), a.view())
        assert np.array_equal(b.initial, a.initial) and b.initial.shape == (2, D if first else 0)
