"""The parameter table and its checks (DEVELOPERS.md: one table, bad input named with value and range)."""
import math

import pytest

from peterfmu.parameters import PARAMETERS, ParameterError, Values, parse_assignment, table

PAPER_FOOTNOTE = {"kappa_b": 299.6, "kappa_t": 6.77e-9, "I11": 2.76e-4, "I22": 2.76e-4, "I33": 3.71e-5,
                  "m": 0.106, "l0": 0.65, "l1": 0.11}


def test_defaults_are_the_seed_papers_footnote_values():
    for name, value in PAPER_FOOTNOTE.items():
        assert PARAMETERS[name].default == value  # exact: copied from footnote 1
    assert PARAMETERS["g"].default == 9.81
    assert PARAMETERS["paper_eq1"].default is False


def test_every_row_has_unit_bounds_and_description():
    for p in PARAMETERS.values():
        assert p.unit and p.description and p.source
        assert p.lower <= p.upper


def test_cube_centre_follows_l0_plus_l1_until_set():
    assert Values("single").values["l_c"] == pytest.approx(0.76, rel=1e-15)
    assert Values("single", {"l0": 0.5}).values["l_c"] == pytest.approx(0.61, rel=1e-15)
    assert Values("single", {"l0": 0.5, "l_c": 0.7}).values["l_c"] == 0.7


@pytest.mark.parametrize("name, value, match", [
    ("m", 0.0, r"parameter m = 0.0 \[kg\] is out of range: allowed \(0, 100\] kg"),
    ("m", -1.0, r"parameter m = -1.0 .*allowed \(0, 100\] kg"),
    ("I11", -1e-4, r"parameter I11 = -0.0001 .*allowed \(0, 10\] kg.m2"),
    ("l0", 0.0, r"parameter l0 = 0.0 .*allowed \(0, 10\] m"),
    ("l1", -0.1, r"parameter l1 = -0.1"),
    ("kappa_t", 0.0, r"parameter kappa_t = 0.0 .*N.m/rad"),
    ("kappa_b", -5.0, r"parameter kappa_b = -5.0 .*N/m"),
    ("theta0", 0.2, r"parameter theta0 = 0.2 \[rad\] is out of range: allowed \[-0.1, 0.1\] rad"),
    ("eta0", -0.5, r"parameter eta0 = -0.5"),
    ("m", math.nan, r"parameter m = nan is not finite"),
    ("g", math.inf, r"parameter g = inf is not finite"),
])
def test_non_physical_parameter_is_rejected_with_name_value_and_range(name, value, match):
    with pytest.raises(ParameterError, match=match):
        Values("single", {name: value})


def test_inertia_violating_the_triangle_inequality_is_rejected():
    with pytest.raises(ParameterError, match=r"I33 = 0.001 \[kg.m2\] exceeds the sum .*I33 <= I11 \+ I22"):
        Values("single", {"I33": 1e-3})


def test_unknown_parameter_is_rejected_with_the_allowed_names():
    with pytest.raises(ParameterError, match=r"parameter 'mass' is unknown for the single model: allowed m, I11"):
        Values("single", {"mass": 1.0})
    with pytest.raises(ParameterError, match=r"'a_m' is unknown for the single model"):
        parse_assignment("a_m=1", "single")


def test_set_syntax_errors_are_named():
    with pytest.raises(ParameterError, match=r"--set 'theta0' is not NAME=VALUE"):
        parse_assignment("theta0", "single")
    with pytest.raises(ParameterError, match=r"parameter theta0 = 'x' is not a number"):
        parse_assignment("theta0=x", "single")
    with pytest.raises(ParameterError, match=r"parameter paper_eq1 = 'maybe': allowed true or false"):
        parse_assignment("paper_eq1=maybe", "single")
    assert parse_assignment("paper_eq1=true", "single") == ("paper_eq1", True)


def test_double_model_has_the_tm_names_and_prefixed_crossbar_names():
    names = {p.name for p in table("double")}
    assert {"m", "I11", "theta0", "theta_start", "a_m", "a_kappa_t", "a_theta_start"} <= names
    assert not any(n.startswith("a_") for n in {p.name for p in table("single")})
