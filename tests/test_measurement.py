"""Reading measurements: the file contract, and every kind of bad data refused by
name or treated explicitly."""
import numpy as np
import pytest

from peterfmu.measurement import DataError, check_resolution, read_measurement


def write_csv(path, cols: dict):
    names = list(cols)
    np.savetxt(path, np.column_stack([cols[n] for n in names]), delimiter=",", header=",".join(names), comments="")
    return path


@pytest.fixture
def record():
    t = np.arange(5000) / 25.0
    return {"time": t, "x": 1e-6 * np.sin(2 * np.pi * 0.57 * t), "phi": 1e-5 * np.cos(2 * np.pi * 0.0022 * t)}


def test_csv_with_a_subset_of_channels_reads_in_model_order(tmp_path, record):
    cols = {"time": record["time"], "phi": record["phi"], "x": record["x"]}   # PETER lost theta
    m = read_measurement(write_csv(tmp_path / "r.csv", cols))
    assert list(m.channels) == ["x", "phi"] and m.fs == pytest.approx(25.0, rel=1e-12)
    assert m.segments == [(0, 5000)] and m.notes == []
    np.testing.assert_array_equal(m.channels["x"], record["x"])


def test_fast_csv_reader_gives_loadtxts_numbers_bit_for_bit(tmp_path):
    """read_csv uses pandas' C parser (ten times numpy.loadtxt, peterfmu bench): on 17-digit values
    over 30 decades it must return exactly loadtxt's doubles; a short row is still refused."""
    rng = np.random.default_rng(1)
    t = np.arange(2000) / 25.0
    cols = {"time": t, "x": rng.standard_normal(2000) * 10.0 ** rng.uniform(-20, -2, 2000)}
    path = tmp_path / "r.csv"
    np.savetxt(path, np.column_stack(list(cols.values())), delimiter=",", header="time,x", comments="", fmt="%.17g")
    m = read_measurement(path)
    np.testing.assert_array_equal(m.channels["x"], np.loadtxt(path, delimiter=",", skiprows=1)[:, 1])
    path.write_text(path.read_text() + "80.0\n")
    with pytest.raises(DataError, match=r"row 2001 has 1 cells under 2 names"):
        read_measurement(path)


def test_hdf5_datasets_and_table_read_the_same(tmp_path, record):
    import h5py
    with h5py.File(tmp_path / "a.h5", "w") as f:
        for k, v in record.items():
            f[k] = v
    with h5py.File(tmp_path / "b.h5", "w") as f:
        f["table"] = np.column_stack(list(record.values()))
        f["table"].attrs["columns"] = list(record)
    a, b = read_measurement(tmp_path / "a.h5"), read_measurement(tmp_path / "b.h5")
    np.testing.assert_array_equal(a.array(), b.array())
    assert list(a.channels) == ["x", "phi"]


@pytest.mark.parametrize("change, match", [
    (lambda c: c.update(time=c["time"][::-1].copy()), r"time is not increasing at sample 1"),
    (lambda c: c["time"].__setitem__(slice(100, None), c["time"][100:] + 0.01), r"time is not uniform at sample 100"),
    (lambda c: c.update(xx=c.pop("x")), r"column 'xx' is unknown: allowed time, x, y, z, theta, eta, phi"),
    (lambda c: c.update(x=c["x"] * 1e6), r"channel x reaches 1, beyond 0.05 m: the file looks like it is in mm or um"),
    (lambda c: c.update(phi=c["phi"] * 1e6), r"channel phi reaches 10, beyond 1 rad: .*degrees"),
    (lambda c: c.pop("time"), r"no column 'time'"),
])
def test_bad_files_are_refused_by_name(tmp_path, record, change, match):
    cols = {k: v.copy() for k, v in record.items()}
    change(cols)
    with pytest.raises(DataError, match=match):
        read_measurement(write_csv(tmp_path / "r.csv", cols))


def test_a_millimetre_displacement_is_still_metres(tmp_path, record):
    cols = dict(record, x=record["x"] * 1e3)                                # 1 mm: inside the sensor
    assert np.max(np.abs(read_measurement(write_csv(tmp_path / "r.csv", cols)).channels["x"])) == pytest.approx(1e-3)


def test_duplicate_column_is_refused(tmp_path, record):
    path = tmp_path / "d.csv"
    np.savetxt(path, np.column_stack([record["time"], record["x"], record["x"]]), delimiter=",",
               header="time,x,x", comments="")
    with pytest.raises(DataError, match=r"column 'x' appears twice"):
        read_measurement(path)


def test_nan_gaps_are_segmented_and_reported_or_refused(tmp_path, record):
    cols = {k: v.copy() for k, v in record.items()}
    cols["x"][1000:1010] = np.nan
    path = write_csv(tmp_path / "g.csv", cols)
    m = read_measurement(path)
    assert m.segments == [(0, 1000), (1010, 5000)]
    assert "10 sample(s) with NaN: the record is split into 2 segment(s) of 40 s, 159.6 s" in m.notes[0]
    with pytest.raises(DataError, match=r"10 sample\(s\) with NaN, the first at t = 40.0 s \(gaps='refuse'"):
        read_measurement(path, gaps="refuse")


def test_a_record_too_short_for_the_lines_is_refused(tmp_path, record):
    m = read_measurement(write_csv(tmp_path / "r.csv", record))           # 200 s at 25 Hz
    check_resolution(m, [0.558, 0.572])                                     # 2.8 bins apart: fine
    with pytest.raises(DataError, match=r"holds 0.44 cycles of the 0.0022 Hz line: allowed at least 10"):
        check_resolution(m, [0.0022, 0.57])
    with pytest.raises(DataError, match=r"lines 0.57 and 0.5701 Hz are 0.02 resolution bins apart"):
        check_resolution(m, [0.57, 0.5701])
    with pytest.raises(DataError, match=r"the 20 Hz line is above Nyquist"):
        check_resolution(m, [0.57, 20.0])


def test_unknown_format_and_missing_file_are_named(tmp_path):
    with pytest.raises(DataError, match=r"unknown format '.txt': allowed .csv, .h5, .hdf5"):
        read_measurement(tmp_path / "r.txt")
    with pytest.raises(DataError, match=r"does not exist"):
        read_measurement(tmp_path / "none.csv")
