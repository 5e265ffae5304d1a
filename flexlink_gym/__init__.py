"""FlexLink: a single-link flexible manipulator as a Gymnasium environment and control benchmark."""

from .fem import FiniteElementLink
from .link import FlexibleLink, Linearization, LinkFamily, LinkSimulator, Trajectory
from .params import LinkParams

__all__ = ["FiniteElementLink", "FlexibleLink", "Linearization", "LinkFamily", "LinkParams", "LinkSimulator", "Trajectory"]
__version__ = "0.1.0"
