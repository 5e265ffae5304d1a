"""Payload-aware demonstrations (warm_start.payload_plants): each plan on the plant the training env draws."""

from __future__ import annotations

import numpy as np
import pytest

import flexlink_gym  # noqa: F401  (registers FlexLink-v0)
from agents.config import AgentSettings
from agents.demonstrations import WarmStart, draw_episodes, expert_plans, plant_env_kwargs, rollout_on_plants
from flexlink_gym import FlexibleLink, LinkParams

# 80 control steps: a move and its settling; payloads 0.3 .. 0.72 kg (m_p/m 0.2 .. 0.5)
SHORT = {"episode_duration": 0.4, "payload_mass_range": [0.3, 0.72], "damping_ratio_range": [0.0, 0.03]}


@pytest.fixture(scope="module")
def payload_plans():
    """Two min_cost plans, each on its drawn plant (the run's private cache, tests/conftest.py)."""
    theta0, target, plants = draw_episodes(SHORT, 2, seed=3)
    return expert_plans(SHORT, theta0, target, plants=plants), plants


def test_plants_are_the_payload_and_damping_the_training_env_draws_with_each_manoeuvre():
    """FlexLinkTask's reset draws θ0, the move, then the payload and the damping ratio, in that order,
    from Gymnasium's seeded generator; the plant is the nominal link with those two values."""
    from gymnasium.utils import seeding

    kwargs = {"theta0_range": [-0.2, 0.4], "move_range": [0.1, 0.3], **SHORT}
    theta0, target, plants = draw_episodes(kwargs, 5, seed=7)
    rng, _ = seeding.np_random(7)
    expected_theta0 = rng.uniform(-0.2, 0.4, 5)
    expected_target = expected_theta0 + rng.uniform(0.1, 0.3, 5)
    payload, damping = rng.uniform(0.3, 0.72, 5), rng.uniform(0.0, 0.03, 5)
    np.testing.assert_allclose(theta0, expected_theta0, atol=1e-7)
    np.testing.assert_allclose(target, expected_target, atol=1e-7)
    np.testing.assert_allclose([p.payload_mass for p in plants], payload, rtol=1e-12)
    np.testing.assert_allclose([p.damping_ratio for p in plants], damping, rtol=1e-12)
    assert plants[0].replace(payload_mass=0.0, damping_ratio=0.0) == LinkParams()
    assert "payload_mass_range" not in plant_env_kwargs(kwargs, plants[0])
    # without ranges every plant is the nominal link
    assert set(draw_episodes({"episode_duration": 0.4}, 3, seed=7)[2]) == {LinkParams()}


def test_each_plan_holds_its_own_plants_payload_at_the_end(payload_plans):
    """A rest-to-rest plan ends holding the target against gravity: τ → g cosθ_f (ρAL²/2 + m_p L) + the
    static sag's share, i.e. the holding torque of that plant (not the nominal link's, 1.5 N·m lower per 0.2 kg)."""
    plans, plants = payload_plans
    for plan, params in zip(plans, plants):
        hold = FlexibleLink(params).holding_torque(plan.target)
        nominal = FlexibleLink(LinkParams()).holding_torque(plan.target)
        assert abs(plan.torques[-1] - hold) < 0.05 * abs(hold - nominal)


def test_noise_free_expert_on_its_own_plant_replays_that_plants_plan(payload_plans):
    """On its own plant x = x_plan, so the tracking term is zero and the env's return is the plan's."""
    plans, plants = payload_plans
    demo = rollout_on_plants(plans, plants, SHORT, AgentSettings(gravity_feedforward=True), rollouts=1, noise=0.0,
                             seed=0)
    assert demo.observations.shape == (80, 2, 10) and demo.alive.all()
    np.testing.assert_allclose(demo.env_returns, demo.plan_returns, rtol=1e-6)


def test_demonstrations_with_a_history_see_the_executed_actions(payload_plans):
    """With HistoryObservation(k=3) the agent's observation is the history: at step 0 the first
    observation three times and zero actions; from step 1 the newest action is the executed one."""
    plans, plants = payload_plans
    agent = AgentSettings(max_torque_rate=15.0, drop=("time",), angle_error=True, history=3)
    demo = rollout_on_plants(plans, plants, SHORT, agent, rollouts=2, noise=0.0, seed=0)
    K, B, width = demo.observations.shape
    assert (K, B, width) == (80, 4, 33)
    first = demo.observations[0]
    np.testing.assert_array_equal(first[:, 0:10], first[:, 20:30])
    np.testing.assert_array_equal(first[:, 30:], 0.0)
    np.testing.assert_allclose(demo.observations[1:, :, -1], np.clip(demo.actions[:-1], -1, 1), atol=1e-7)
    np.testing.assert_array_equal(demo.observations[1:, :, 10:20], demo.observations[:-1, :, 20:30])


def test_payload_plants_must_be_a_bool():
    assert WarmStart.from_mapping({"payload_plants": True}).payload_plants is True
    with pytest.raises(ValueError, match="warm_start.payload_plants='yes'"):
        WarmStart.from_mapping({"payload_plants": "yes"})
