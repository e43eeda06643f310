"""Every effect of the catalogue built into SinglePendulum.fmu (pythonfmu), driven by fmpy only:
the FMU passes fmpy's validation, declares the effect's parameters with their units (SI base
units in its UnitDefinitions) and bounds, and its outputs move when they are set."""
import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from peterfmu.build import build_fmus
from peterfmu.effects import CATALOGUE, resolve
from peterfmu.fmu import base_unit
from peterfmu.fmusim import run_fmu
from peterfmu.parameters import ParameterError

START = {"theta_start": 1e-5, "eta_start": 2e-5, "phi_start": 1e-4, "delta_start": 1e-7}


def _acting_value(effect, row):
    """A value of ``row`` at which the effect acts: half the end of its search range, else 1 % into its bounds."""
    lo, hi = effect.search.get(row.name, (row.lower, row.upper))
    if row.name in effect.search:
        return hi / 2 if hi != 0 else lo / 2
    return row.lower + 0.01 * (row.upper - row.lower)


@pytest.mark.parametrize("name", sorted(CATALOGUE))
def test_an_fmu_built_with_each_catalogue_effect_validates_and_the_effect_acts(name, tmp_path):
    """Build, fmpy validate (no problem reported), the parameters' units and bounds as in the
    effect's table with base units from peterfmu.fmu.base_unit; then 400 s at 0.1 s steps from a
    ringing start with the effect's parameters at acting values differ from the run at their
    defaults (no effect) by more than 1e-6 of the motion (round-off is 1e-12)."""
    effect = resolve([name])[0]
    fmu = build_fmus(tmp_path, models=("single",), effects=(name,), companions=False)[0]
    assert validate_fmu(str(fmu)) == []
    md = read_model_description(str(fmu))
    variables = {v.name: v for v in md.modelVariables}
    units = {u.name: u.baseUnit for u in md.unitDefinitions}
    for row in effect.params:
        v = variables[row.name]
        assert (v.unit or "1") == row.unit
        assert float(v.min) == pytest.approx(row.lower) and float(v.max) == pytest.approx(row.upper)
        if row.unit != "1":
            expected = base_unit(row.unit)
            got = {k: getattr(units[row.unit], k) for k in ("kg", "m", "s", "A", "K", "rad")}
            assert {k: e for k, e in got.items() if e} == expected
    if not effect.params:  # (misalignment frees table rows: the FMU's variables are the table's)
        return
    t, off = run_fmu(fmu, START, stop_time=400.0, step=0.1)
    _, on = run_fmu(fmu, {**START, **{r.name: _acting_value(effect, r) for r in effect.params}},
                    stop_time=400.0, step=0.1)
    assert np.all(np.isfinite(on))
    scale = np.max(np.abs(off), axis=0)
    assert np.max(np.abs(on - off) / np.where(scale > 0, scale, 1.0)) > 1e-6


@pytest.mark.parametrize("unit, match", [
    ("furlong", "'furlong' is not one of m, kg, s, rad"),
    ("m/s/rad", "over at most one '/'"),
    ("m^2", "'m\\^2' is not one of"),
])
def test_a_unit_that_is_not_made_of_si_symbols_is_refused_by_name(unit, match):
    with pytest.raises(ParameterError, match=match):
        base_unit(unit)


def test_an_effect_file_whose_parameter_has_an_unknown_unit_is_refused_before_building(tmp_path):
    """The build names the effect, the parameter and the unit, and writes nothing."""
    f = tmp_path / "odd_unit.py"
    f.write_text('''
from peterfmu.effects import Effect, register
from peterfmu.parameters import Param


@register
class OddUnit(Effect):
    name = "odd_unit"
    params = (Param("odd_k", 0.0, "furlong", -1.0, 1.0, "a stiffness in odd units", "test"),)

    def apply(self, lin, values):
        return lin
''')
    out = tmp_path / "out"
    with pytest.raises(ParameterError, match="effect odd_unit, parameter odd_k: unit 'furlong'"):
        build_fmus(out, models=("single",), effects=("odd_unit",), effect_files=(str(f),), companions=False)
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.parametrize("kind", ["pythonfmu", "native FMI 2.0", "native FMI 3.0"])
def test_fmus_built_with_start_values_start_there_and_ring_at_their_lines(kind, tmp_path):
    """``build --set kappa_b=400 --set l_c=0.7`` (l_c derived from l0 + l1 by default): the
    modelDescription's starts are those values, and an fmpy run that sets no parameter rings at the
    model's lines for them (torsion, swing, bounce of the eigenproblem at kappa_b = 400 N/m, l_c =
    0.7 m: the bounce at 9.78 Hz instead of 8.46 Hz), to 1e-8 relative as the table's FMUs do."""
    from peterfmu.model import assemble
    from peterfmu.modes import normal_modes
    from peterfmu.native import build_native, build_native3
    start = {"kappa_b": 400.0, "l_c": 0.7}
    if kind == "pythonfmu":
        fmu = build_fmus(tmp_path, models=("single",), start=start, companions=False)[0]
    elif kind == "native FMI 2.0":
        fmu = build_native(tmp_path, models=("single",), start=start)[0]
    else:
        fmu = build_native3(tmp_path, models=("single",), start=start)[0]
    assert validate_fmu(str(fmu)) == []
    md = {v.name: v for v in read_model_description(str(fmu)).modelVariables}
    assert float(md["kappa_b"].start) == 400.0 and float(md["l_c"].start) == 0.7
    from peterfmu.fmusim import measure_lines
    t, y = run_fmu(fmu, START, stop_time=2000.0, step=0.04)
    f = np.array([m.frequency_hz for m in normal_modes(assemble("single", start))])
    assert f[3] == pytest.approx(8.46 * np.sqrt(400.0 / 299.6), rel=2e-3)
    chk = measure_lines(y, 25.0, [f[0], f[1], f[3]])
    assert chk.relative_residual < 1e-9
    assert np.max(np.abs(chk.relative_error)) < 1e-8


@pytest.mark.parametrize("argv, match", [
    (["--set", "bogus=1"], "parameter 'bogus' is unknown for the single model"),
    (["--set", "kappa_b=-1"], "kappa_b"),
    (["--models", "single", "--set", "kappa_a=1e-6"], "parameter 'kappa_a' is unknown for the single model"),
])
def test_a_bad_start_value_is_refused_by_name_before_building(argv, match, tmp_path, capsys):
    from peterfmu.cli import main
    out = tmp_path / "out"
    assert main(["build", "--out", str(out), "--models", "single", *argv[argv[0] == "--models" and 2 or 0:]]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err, err
    assert not out.exists() or not any(out.rglob("*.fmu"))
