"""Helpers shared by the FMU tests (imported from the tests folder, which pytest puts on sys.path)."""
import re

import pytest
from fmpy.fmi1 import FMICallException

from peterfmu.fmusim import slave


def refused_at_initialization(fmu, instance, name, value, log):
    """Instantiate ``fmu``, set parameter ``name`` = ``value`` in initialization mode and check that
    leaving it fails with fmi2Error (status 3) and that ``instance``'s log has an error; returns
    (slave, error messages of that instance) with the slave not yet freed."""
    s, vr = slave(fmu, instance, log)
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    s.setReal([vr[name]], [value])
    with pytest.raises(FMICallException, match=r"status 3 \(error\)"):
        s.exitInitializationMode()
    return s


def logged_error(log, instance, match) -> bool:
    """Whether ``instance`` logged an error (status 3) whose message matches ``match``."""
    return any(i == instance and st == 3 and re.search(match, m) for i, st, m in log.messages)
