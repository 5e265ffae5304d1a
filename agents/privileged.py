"""A privileged critic: the value network sees the true state, the actor only what a rig measures.

`PrivilegedCriticPolicy` is SB3's `ActorCriticPolicy` (separate feature extractors for the actor and
the critic) on observations whose last `critic_inputs` entries are the true state that
`flexlink_gym.wrappers.CriticState` appends ([θ, a, θ̇, ȧ], 2+2n entries; with `plant: true` also the
episode's payload mass [kg] and damping ratio, 2+2n+2). The actor's feature
extractor multiplies those entries by zero, so its mean action, and the gradient into its weights,
never depend on them; the critic reads every entry. The critic is used in training only (PPO's
advantages, the warm start's value fit), so a deployed policy runs from the sensors alone:
`agents.policy.FlexLinkPolicy` fills the state entries with zeros.

The yml names it with `policy: PrivilegedCriticPolicy`, `critic_inputs` in `policy_kwargs` (checked
to be CriticState's entries for the env's link by `agents.config.policy_class`) and `CriticState` last in
`env_wrapper` (asymmetric actor-critic: Pinto et al. 2018, "Asymmetric Actor Critic for Image-Based
Robot Learning").
"""

from __future__ import annotations

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from flexlink_gym.physics.checks import check_integer


class ActorFeatures(BaseFeaturesExtractor):
    """The flat observation with its last `critic_inputs` entries zeroed: (B, D) -> (B, D)."""

    def __init__(self, observation_space: spaces.Box, critic_inputs: int):
        size = int(observation_space.shape[0])
        super().__init__(observation_space, size)
        mask = th.ones(size)
        mask[size - critic_inputs:] = 0.0
        self.register_buffer("mask", mask, persistent=False)  # not in the state dict: rebuilt from critic_inputs

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return th.flatten(observations, start_dim=1) * self.mask


class PrivilegedCriticPolicy(ActorCriticPolicy):
    """ActorCriticPolicy whose actor does not see the last `critic_inputs` observation entries (module docstring)."""

    def __init__(self, observation_space: spaces.Box, action_space: spaces.Space, lr_schedule, critic_inputs: int = 0,
                 **kwargs):
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise ValueError(f"observation_space={observation_space!r} is invalid: expected a flat Box")
        self.critic_inputs = check_integer("policy_kwargs.critic_inputs", critic_inputs, 1,
                                           int(observation_space.shape[0]) - 1)
        kwargs["share_features_extractor"] = False
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)
        self.pi_features_extractor = ActorFeatures(observation_space, self.critic_inputs)
        self.features_extractor = self.pi_features_extractor

    def _get_constructor_parameters(self) -> dict:
        data = super()._get_constructor_parameters()
        data["critic_inputs"] = self.critic_inputs
        return data
