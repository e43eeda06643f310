"""The command line: every user mistake is one named line on stderr, exit status 2, no traceback."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

PETERFMU = str(Path(sys.executable).with_name("peterfmu"))


def run(*args):
    return subprocess.run([PETERFMU, *args], capture_output=True, text=True)


@pytest.mark.parametrize("args, message", [
    (["modes", "--set", "m=-1"], r"parameter m = -1.0 [kg] is out of range: allowed (0, 100] kg"),
    (["modes", "--set", "I33=1"], "exceeds the sum of the other two principal moments"),
    (["modes", "--set", "theta0=0.3"], "parameter theta0 = 0.3 [rad] is out of range: allowed [-0.1, 0.1] rad"),
    (["modes", "--set", "kappa_t=nan"], "parameter kappa_t = nan is not finite"),
    (["modes", "--set", "mass=1"], "parameter 'mass' is unknown for the single model"),
    (["modes", "--model", "double", "--set", "a_m=0"], "parameter a_m = 0.0 [kg] is out of range"),
    (["cosim", "--ssp", "missing.ssp"], "SSP file 'missing.ssp' does not exist"),
])
def test_bad_input_is_one_named_line_and_exit_2(args, message):
    res = run(*args)
    assert res.returncode == 2
    assert message in res.stderr
    assert "Traceback" not in res.stderr and res.stdout == ""


def test_modes_json_is_one_object_with_every_mode():
    res = run("modes", "--model", "double", "--json")
    assert res.returncode == 0
    out = json.loads(res.stdout)
    assert len(out["modes"]) == 8 and {"frequency_hz", "name", "channels"} <= set(out["modes"][0])
