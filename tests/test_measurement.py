import numpy as np
import pytest

from allsource.measurement import LogFormatError, Measurement, read_log, sort_by_arrival, write_log


def _sample():
    return [Measurement.make("imu", 0.01, [0, 0, 9.81, 0, 0, 0.1]),
            Measurement.make("gps", 1.0, [1.5, -2.25, 0.125], t_arrival=1.3,
                             covariance=np.diag([4.0, 4.0, 9.0])),
            Measurement.make("baro", 0.5, [101325.0], t_arrival=0.6)]


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_round_trip(tmp_path, suffix):
    ms = _sample()
    back = read_log(write_log(tmp_path / f"log{suffix}", ms))
    assert len(back) == len(ms)
    for a, b in zip(ms, back):
        assert (a.sensor_id, a.t_valid, a.t_arrival) == (b.sensor_id, b.t_valid, b.t_arrival)
        np.testing.assert_array_equal(a.value, b.value)
        if a.covariance is None:
            assert b.covariance is None
        else:
            np.testing.assert_array_equal(a.covariance_matrix(), b.covariance_matrix())


def test_sort_by_arrival():
    order = [m.sensor_id for m in sort_by_arrival(_sample())]
    assert order == ["imu", "baro", "gps"]


def test_wrong_version_and_malformed(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq
    p = tmp_path / "old.parquet"
    pq.write_table(pa.table({"sensor_id": ["a"], "t_valid": [0.0], "t_arrival": [0.0], "value": [[1.0]]}), p)
    with pytest.raises(LogFormatError, match="version"):
        read_log(p)
    c = tmp_path / "bad.csv"
    c.write_text("sensor_id,t_valid,t_arrival,value\ngps,abc,1,1 2 3\n")
    with pytest.raises(LogFormatError, match="line 2"):
        read_log(c)
    c.write_text("id,time\n")
    with pytest.raises(LogFormatError, match="header"):
        read_log(c)
    with pytest.raises(FileNotFoundError):
        read_log(tmp_path / "missing.parquet")


def test_hand_written_csv(tmp_path):
    c = tmp_path / "hand.csv"
    c.write_text("# written by hand\nsensor_id,t_valid,t_arrival,value\ngps,1.0,,1 2 3\n")
    (m,) = read_log(c)
    assert m.t_arrival == 1.0 and list(m.value) == [1, 2, 3]


@pytest.mark.parametrize("column", ["value", "covariance"])
def test_a_parquet_log_of_nested_cells_is_a_clear_error(tmp_path, column):
    # a value written as [[x, y, z]] ran into an IndexError in the start checks
    import pyarrow as pa
    import pyarrow.parquet as pq
    from allsource.measurement import _SCHEMA
    nested = pa.list_(pa.list_(pa.float64()))
    fields = [("sensor_id", pa.string()), ("t_valid", pa.float64()), ("t_arrival", pa.float64()),
              ("value", nested if column == "value" else pa.list_(pa.float64())),
              ("covariance", nested if column == "covariance" else pa.list_(pa.float64()))]
    cell = [[0.0, 0.0, 0.0]]
    table = pa.table({"sensor_id": ["gps"], "t_valid": [0.0], "t_arrival": [0.0],
                      "value": [cell if column == "value" else [0.0, 0.0, 0.0]],
                      "covariance": [cell if column == "covariance" else None]},
                     schema=pa.schema(fields, metadata=_SCHEMA.metadata))
    pq.write_table(table, tmp_path / "nested.parquet")
    with pytest.raises(LogFormatError, match=f"column {column} is list.*one flat list of numbers"):
        read_log(tmp_path / "nested.parquet")
