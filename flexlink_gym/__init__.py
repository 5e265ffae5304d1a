"""FlexLink: a single-link flexible manipulator as a Gymnasium environment and control benchmark."""

from .physics import FiniteElementLink, FlexibleLink, Linearization, LinkFamily, LinkParams, LinkSimulator, Trajectory
from .env import FlexLinkEnv
from .vector_env import FlexLinkVectorEnv

import gymnasium

gymnasium.register(id="FlexLink-v0", entry_point="flexlink_gym.env:FlexLinkEnv",
                   vector_entry_point="flexlink_gym.vector_env:FlexLinkVectorEnv", max_episode_steps=200)

__all__ = ["FiniteElementLink", "FlexLinkEnv", "FlexLinkVectorEnv", "FlexibleLink", "Linearization", "LinkFamily", "LinkParams", "LinkSimulator", "Trajectory"]
__version__ = "0.1.0"
