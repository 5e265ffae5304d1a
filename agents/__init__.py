"""The Stable-Baselines3 side of FlexLink: PPO set-up, the vector-env adapter, callbacks, baseline
policies with `predict()`, evaluation."""


def __getattr__(name: str):
    # `from agents import load_policy`, imported lazily: agents.baselines stays free of torch/SB3.
    if name == "load_policy":
        from .policy import load_policy

        return load_policy
    raise AttributeError(f"module 'agents' has no attribute {name!r}")
