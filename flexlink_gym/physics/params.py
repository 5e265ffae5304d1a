"""Physical parameters of the flexible link (SI units), validated on construction."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping, Sequence, Union

import numpy as np

from .checks import check_integer, check_real

MODE_SHAPES = ("clamped-free", "clamped-mass")
MAX_MODES = 8


@dataclass(frozen=True)
class LinkParams:
    """A steel strip clamped to a motor hub, turning in the vertical plane.

    Defaults are Table 1 of the paper. The hub inertia is not given there; 0.1 kg·m² is an
    assumption (about a third of the link's own inertia about the hub, a small DC motor hub).
    """

    length: float = 0.762  # L [m]
    area: float = 2.42e-4  # A, cross-section [m²]
    youngs_modulus: float = 2e11  # E [Pa]
    density: float = 7836.63  # ρ [kg/m³]
    area_moment: float = 20.655e-11  # I, second moment of area [m⁴]
    hub_inertia: float = 0.1  # I_r [kg·m²], assumed
    payload_mass: float = 0.0  # m_p [kg], point mass at the tip
    payload_inertia: float = 0.0  # J_p [kg·m²], rotary inertia of the payload about the tip
    damping_ratio: Union[float, Sequence[float]] = 0.0  # ξ, one value or one per mode [-]
    gravity: float = 9.81  # g [m/s²]; 0 gives the horizontal plane
    n_modes: int = 2  # assumed modes
    mode_shapes: str = "clamped-free"  # or "clamped-mass" (tip-mass-corrected)
    geometric_stiffening: bool = False  # centrifugal axial-force stiffening

    def __post_init__(self) -> None:
        for name in ("length", "area", "youngs_modulus", "density", "area_moment", "hub_inertia"):
            check_real(name, getattr(self, name), low=0.0, low_open=True)
        for name in ("payload_mass", "payload_inertia", "gravity"):
            check_real(name, getattr(self, name), low=0.0)
        object.__setattr__(self, "n_modes", check_integer("n_modes", self.n_modes, 1, MAX_MODES))
        if self.mode_shapes not in MODE_SHAPES:
            raise ValueError(f"mode_shapes={self.mode_shapes!r} is invalid: expected one of {MODE_SHAPES}")
        if not isinstance(self.geometric_stiffening, (bool, np.bool_)):
            raise ValueError(f"geometric_stiffening={self.geometric_stiffening!r} is invalid: expected a bool")
        object.__setattr__(self, "geometric_stiffening", bool(self.geometric_stiffening))
        xi = self.damping_ratio
        if np.ndim(xi) == 0:
            check_real("damping_ratio", xi, low=0.0, high=1.0, high_open=True)
            object.__setattr__(self, "damping_ratio", float(xi))
        else:
            values = tuple(xi)
            if len(values) != self.n_modes:
                raise ValueError(
                    f"damping_ratio={xi!r} is invalid: expected one value or {self.n_modes} values (one per mode)"
                )
            for v in values:
                check_real("damping_ratio", v, low=0.0, high=1.0, high_open=True)
            object.__setattr__(self, "damping_ratio", tuple(float(v) for v in values))

    # Derived quantities
    @property
    def mass_per_length(self) -> float:
        """ρA [kg/m]."""
        return self.density * self.area

    @property
    def link_mass(self) -> float:
        """m = ρAL [kg]."""
        return self.density * self.area * self.length

    @property
    def flexural_rigidity(self) -> float:
        """EI [N·m²]."""
        return self.youngs_modulus * self.area_moment

    @property
    def payload_ratio(self) -> float:
        """m_p / m [-]."""
        return self.payload_mass / self.link_mass

    @property
    def rigid_inertia(self) -> float:
        """J0 = I_r + ρAL³/3 + m_p L² + J_p, inertia of the undeformed link about the hub [kg·m²]."""
        L = self.length
        return self.hub_inertia + self.mass_per_length * L**3 / 3 + self.payload_mass * L**2 + self.payload_inertia

    @property
    def gravity_moment(self) -> float:
        """g (ρAL²/2 + m_p L): gravity torque of the undeformed horizontal link [N·m]."""
        L = self.length
        return self.gravity * (self.mass_per_length * L**2 / 2 + self.payload_mass * L)

    def damping_ratios(self, count: int | None = None) -> np.ndarray:
        """Damping ratio per mode, (count,); beyond the given values the last one is repeated."""
        count = self.n_modes if count is None else count
        xi = np.atleast_1d(np.asarray(self.damping_ratio, dtype=float))
        return np.concatenate([xi, np.full(max(0, count - xi.size), xi[-1])])[:count]

    def replace(self, **changes: Any) -> "LinkParams":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def coerce(cls, value: "LinkParams | Mapping[str, Any] | None") -> "LinkParams":
        """Accept a LinkParams, a dict of its fields or None (defaults)."""
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, Mapping):
            unknown = set(value) - {f.name for f in dataclasses.fields(cls)}
            if unknown:
                raise ValueError(
                    f"params has unknown field(s) {sorted(unknown)}: expected fields of LinkParams "
                    f"{[f.name for f in dataclasses.fields(cls)]}"
                )
            return cls(**value)
        raise ValueError(f"params={value!r} is invalid: expected a LinkParams, a dict or None")

