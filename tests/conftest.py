"""Shared fixtures: the FMUs are built once per test session into a temporary folder."""
import os
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # tiny matrices: threaded BLAS only slows the parallel fits
import pytest

from peterfmu.build import build_fmus

PAPER_ANGLES = {"theta0": 0.036, "eta0": -0.0084}
"""The misalignment the seed paper fits to its 1-DoF data (Sec. 2, after eq. 1) [rad]."""


@pytest.fixture(scope="session")
def fmu_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("fmus")
    build_fmus(out)
    return out


@pytest.fixture(scope="session")
def native_dir(tmp_path_factory):
    """The native FMUs: FMI 2.0 in the folder, FMI 3.0 in its fmi3/."""
    from peterfmu.native import build_native, build_native3
    out = tmp_path_factory.mktemp("native")
    build_native(out)
    build_native3(out / "fmi3")
    return out


@pytest.fixture(autouse=True)
def _catalogue_as_shipped():
    """An --effect-file loaded by one test registers its effects in the catalogue; the next test sees
    the catalogue as shipped (a user's electrostatic spring is exactly degenerate with kappa_t)."""
    from peterfmu.effects import CATALOGUE
    saved = dict(CATALOGUE)
    yield
    CATALOGUE.clear()
    CATALOGUE.update(saved)
