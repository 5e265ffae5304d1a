"""FlexLink's physics: parameters, mode shapes, the Lagrangian's coefficients, the batched RK4 core,
`FlexibleLink` (assumed modes) and `FiniteElementLink` (Hermite elements), and the one loop that
steps a link under a controller.

This package imports nothing above it (no gymnasium, task, env, torch or SB3).
"""

from .fem import FiniteElementLink
from .link import FlexibleLink, Linearization, LinkFamily, LinkSimulator, Trajectory
from .params import LinkParams

__all__ = ["FiniteElementLink", "FlexibleLink", "Linearization", "LinkFamily", "LinkParams", "LinkSimulator",
           "Trajectory"]
