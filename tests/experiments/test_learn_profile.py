"""The learning-time benchmark: cells parse, and one cell's row carries the fingerprint it compares."""

from durablevs.experiments.learn_profile import parse_cells, profile_cells


def test_parse_cells():
    assert parse_cells("ur5:2:0,random6:3:4") == [("ur5", 2, 0), ("random6", 3, 4)]


def test_profile_row_has_the_fingerprint():
    (row,) = profile_cells([("ur5", 2, 0)], repeats=1)
    assert row["cell"] == "ur5:2:0" and row["seconds"] > 0
    assert 0.9 < row["ratio"] < 1.1  # a clean zoo cell learns to its noise floor
    assert row["distortion"] == ["none", "none"] and row["outliers"] == 0
    assert row["predicted_ratio"] is not None
