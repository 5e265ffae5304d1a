"""The shipped sensor run, agents/pretrained_sensors (the median seed of the committed five-seed sweep of
agents/hyperparams/ppo_sensors.yml): it loads without unpickling, reads raw sensor observations (no modal
coordinates), and reproduces its committed evaluation (`evaluation/evaluation.json`, written by
`python -m agents.evaluate agents/pretrained_sensors --out agents/pretrained_sensors/evaluation
--no-payload-limits`) on the paper manoeuvre."""

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from flexlink_gym.manoeuvres import PAPER_MANOEUVRE

RUN = Path(__file__).resolve().parents[1] / "agents" / "pretrained_sensors"


def test_the_sensor_run_loads_safely_and_reads_the_sensor_observation():
    from agents import load_policy
    from flexlink_gym.sensors import SensorLayout

    assert not list(RUN.rglob("*.pkl"))
    policy = load_policy(RUN)
    assert policy.env_kwargs["observation"] == "sensors"
    width = len(SensorLayout(False).sensors) + 4  # encoder, strain, then target, theta0, time, previous torque
    obs = np.zeros((1, width), dtype=np.float32)
    action, state = policy.predict(obs, None, np.array([True]), deterministic=True)
    assert np.isfinite(action).all() and state is not None


def test_the_sensor_run_reproduces_its_committed_paper_manoeuvre(committed):
    from agents import load_policy
    from agents.rollout import rollout

    want = json.loads((RUN / "evaluation" / "evaluation.json").read_text())["paper_manoeuvre"]["ppo"]
    policy = load_policy(RUN)
    got = rollout(policy, PAPER_MANOEUVRE, policy.env_kwargs).metrics
    for name in ("final_angle_error", "residual_tip_amplitude", "max_tip_deflection", "return", "torque_variation"):
        assert got[name] == committed(want[name]), name
    assert got["settling_time"] == want["settling_time"]
