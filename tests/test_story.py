"""The bundled paper-story record: reproducible, and showing what the paper saw."""
import numpy as np

from peterfmu.measurement import read_measurement
from peterfmu.story import DATA, RECIPE, write_story


def test_bundled_record_is_regenerated_bit_for_bit(tmp_path):
    """peterfmu.story.write_story with RECIPE's seed rewrites validation/data/paper_story.h5 exactly
    (float32 channels: tolerance zero)."""
    fresh = read_measurement(write_story(tmp_path / "story.h5"))
    bundled = read_measurement(DATA)
    assert list(bundled.channels) == ["x", "y", "z", "theta", "eta", "phi"]
    assert bundled.n == int(RECIPE["duration"] * RECIPE["fs"])
    np.testing.assert_array_equal(fresh.array(), bundled.array())


def test_bundled_record_shows_the_papers_three_features():
    """Seed paper, 1-DoF data: a swing doublet split by ~14 mHz, the swing in phi and in z. The
    lines found in the record (peterfmu.lines) must show them: two lines 13-16 mHz apart near 0.57 Hz,
    each in z and phi; the ideal model, fitted, leaves the doublet in its innovations, in z and phi
    among other channels."""
    from peterfmu.exact import Problem
    from peterfmu.residuals import compare_fit
    m = read_measurement(DATA)
    pb = Problem(m)
    swing = [ln for ln in pb.lines if 0.3 < ln.frequency_hz < 1.0]
    assert len(swing) == 2
    assert 0.013 < swing[1].frequency_hz - swing[0].frequency_hz < 0.016
    assert all({"z", "phi"} <= set(ln.channels) for ln in swing)
    c = compare_fit(pb, pb.fit())
    failed = [u for u in c.unexplained if 0.3 < u["frequency_hz"] < 1.0]
    assert failed and {"z", "phi"} <= {ch for u in failed for ch in u["channels"]}
