"""The shipped payload run, agents/pretrained_payload (seed 4 of the committed five-seed sweep of
agents/hyperparams/ppo_payload.yml): it loads without unpickling, keeps its history as SB3's
recurrent state, and reproduces its committed payload report (`payload_report.json`, written by
`python -m agents.payload_report --policy agents/pretrained_payload --limits --json ...`) point for point."""

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from flexlink_gym.manoeuvres import PAPER_MANOEUVRE

RUN = Path(__file__).resolve().parents[1] / "agents" / "pretrained_payload"


def test_the_payload_run_loads_safely_with_its_history_as_state():
    from agents import load_policy

    assert not list(RUN.rglob("*.pkl"))
    policy = load_policy(RUN)
    env_kwargs = policy.env_kwargs
    assert env_kwargs["payload_mass_range"] == [0.0, 0.8] and "params" not in env_kwargs  # never told the payload
    from flexlink_gym.task import FlexLinkTask

    obs = np.zeros((1, FlexLinkTask().obs_size), dtype=np.float32)
    _, state = policy.predict(obs, None, np.array([True]), deterministic=True)
    assert state is not None  # the history of the last observations and actions


@pytest.mark.parametrize("ratio, damping", [(0.3, 0.01), (0.45, 0.03)])
def test_the_payload_run_reproduces_its_committed_grid_points(ratio, damping, committed):
    from agents import load_policy
    from agents.payload_report import plant
    from agents.rollout import rollout

    report = json.loads((RUN / "payload_report.json").read_text())
    point = next(p for p in report["grid"] if p["payload_ratio"] == ratio and p["damping_ratio"] == damping)
    policy = load_policy(RUN)
    metrics = rollout(policy, PAPER_MANOEUVRE, policy.env_kwargs, plant(ratio, damping)).metrics
    want = point["controllers"]["ppo"]
    for name in ("final_angle_error", "residual_tip_amplitude", "max_tip_deflection", "return", "torque_variation"):
        assert metrics[name] == committed(want[name]), name
    assert metrics["settling_time"] == want["settling_time"]
