"""The committed generated kinematics are exactly what the sympy derivation produces now (sympy is a
dev dependency: pip install -e '.[dev]')."""
from pathlib import Path



def test_generated_kinematics_are_up_to_date():
    from peterfmu import derive
    assert Path(derive.GENERATED).read_text() == derive.generate(), "run: python -m peterfmu.derive"
