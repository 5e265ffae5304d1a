"""LinkParams: defaults of Table 1 and validation with errors that name the field."""

import math

import pytest

from flexlink_gym import FlexibleLink, LinkParams


def test_defaults_are_table_1_and_derived_quantities():
    p = LinkParams()
    assert (p.length, p.area, p.youngs_modulus, p.density, p.area_moment) == (0.762, 2.42e-4, 2e11, 7836.63, 20.655e-11)
    assert p.n_modes == 2 and p.mode_shapes == "clamped-free" and p.gravity == 9.81
    # m = ρAL, J0 = I_r + ρAL³/3, G = g ρAL²/2, from the Table-1 values by hand
    assert p.link_mass == pytest.approx(7836.63 * 2.42e-4 * 0.762, rel=1e-12)
    assert p.rigid_inertia == pytest.approx(0.1 + 7836.63 * 2.42e-4 * 0.762**3 / 3, rel=1e-12)
    assert p.gravity_moment == pytest.approx(9.81 * 7836.63 * 2.42e-4 * 0.762**2 / 2, rel=1e-12)
    p2 = p.replace(payload_mass=0.2, payload_inertia=1e-4)
    assert p2.rigid_inertia - p.rigid_inertia == pytest.approx(0.2 * 0.762**2 + 1e-4, rel=1e-12)


@pytest.mark.parametrize(
    "field, value",
    [
        ("length", 0.0), ("length", -1.0), ("length", math.nan), ("area", math.inf), ("youngs_modulus", 0),
        ("density", -5.0), ("area_moment", 0.0), ("hub_inertia", 0.0), ("hub_inertia", -0.1),
        ("payload_mass", -0.1), ("payload_inertia", -1e-3), ("gravity", -9.81), ("gravity", math.nan),
        ("damping_ratio", 1.0), ("damping_ratio", -0.01), ("damping_ratio", (0.1,)), ("damping_ratio", (0.1, 1.5)),
        ("n_modes", 0), ("n_modes", 9), ("n_modes", 2.0), ("n_modes", True), ("mode_shapes", "pinned"),
        ("geometric_stiffening", "yes"), ("length", "0.7"),
    ],
)
def test_bad_parameter_raises_value_error_naming_field(field, value):
    with pytest.raises(ValueError, match=field):
        LinkParams(**{field: value})


def test_damping_per_mode_and_coercion():
    p = LinkParams(damping_ratio=[0.01, 0.05])
    assert p.damping_ratio == (0.01, 0.05)
    assert list(p.damping_ratios(4)) == [0.01, 0.05, 0.05, 0.05]
    assert LinkParams.coerce({"payload_mass": 0.1}).payload_mass == 0.1
    with pytest.raises(ValueError, match="unknown field"):
        LinkParams.coerce({"mass": 0.1})
    with pytest.raises(ValueError, match="params"):
        LinkParams.coerce(3.0)
    assert FlexibleLink({"n_modes": 3}).n == 3
