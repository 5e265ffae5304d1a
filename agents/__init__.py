"""The Stable-Baselines3 side of FlexLink: PPO set-up, the vector-env adapter, callbacks, baseline
policies with `predict()`, evaluation."""
