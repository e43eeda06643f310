"""The bundled paper-story record (issue #5, item 8): reproducible, and showing what the paper saw."""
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
    each in z and phi; the ideal model lacks one line and fails the swing in z and in phi (a missing
line, or a line in a channel where it cannot put it)."""
    from peterfmu.compare import compare
    m = read_measurement(DATA)
    c = compare(m)
    swing = [ln for ln in c.lines if 0.3 < ln.frequency_hz < 1.0]
    assert len(swing) == 2
    assert 0.013 < swing[1].frequency_hz - swing[0].frequency_hz < 0.016
    assert all({"z", "phi"} <= set(ln.channels) for ln in swing)
    kinds = {(mm.kind, ch) for mm in c.mismatches if 0.3 < mm.frequency_hz < 1.0 for ch in mm.channels}
    assert any(k == "missing line" for k, _ in kinds)
    assert {"z", "phi"} <= {ch for _, ch in kinds}
