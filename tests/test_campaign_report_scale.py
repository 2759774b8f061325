"""The campaign report at scale: the table written in pieces, statistics on the columns they need,
the bootstrap in bounded blocks, the ECDF drawn through a bounded number of steps.  Each is
checked against the direct (whole-table) computation it replaces."""
from __future__ import annotations

import io

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from toolbox.report import campaign as R
from toolbox.studies import campaign as C

SPEC = {"name": "scale", "scenario": "line", "controllers": ["nn", "kinematic"],
        "sample": {"method": "random", "seed": 3, "runs": 40, "chunk": 16},
        "vary": {"T": {"dist": "fixed", "value": 0.2}, "friction.step.time": {"dist": "fixed", "value": 0.1},
                 "mass": {"keys": ["params.m"], "dist": "uniform", "low": 0.7, "high": 1.3, "mode": "scale"},
                 "initial.x": {"dist": "uniform", "low": -0.2, "high": 0.2, "mode": "offset"}}}


@pytest.fixture(scope="module")
def result():
    return C.run_campaign(C.load_spec(SPEC))


def test_table_written_in_pieces_equals_the_whole_table(result, tmp_path):
    whole = result.to_pandas()
    buf = io.StringIO()
    whole.to_csv(buf, index=False, lineterminator="\n", float_format="%.17g")
    for chunk in (7, 16, result.n_rows, 10 * result.n_rows):
        pq_path, csv_path = tmp_path / f"t{chunk}.parquet", tmp_path / f"t{chunk}.csv"
        R.write_table(result, pq_path, csv_path, chunk=chunk)
        assert csv_path.read_text(encoding="utf-8") == buf.getvalue(), chunk  # byte for byte
        back = pd.read_parquet(pq_path)
        pd.testing.assert_frame_equal(back, whole, check_exact=True)
        assert pq.ParquetFile(pq_path).metadata.num_row_groups == -(-result.n_rows // chunk)
    # the float columns round-trip exactly through the CSV
    again = pd.read_csv(tmp_path / "t7.csv")
    for col in ("iae_position", "rms_wheel_torque", "draw.mass"):
        np.testing.assert_array_equal(again[col].to_numpy(), whole[col].to_numpy())


def test_row_range_and_column_selection(result):
    whole = result.to_pandas()
    pd.testing.assert_frame_equal(result.to_pandas(5, 12), whole.iloc[5:12].reset_index(drop=True))
    full = result.select("line", "kinematic")
    some = result.select("line", "kinematic", ("sample", "iae_position"))
    assert list(some) == ["sample", "iae_position"]
    for key, col in some.items():
        np.testing.assert_array_equal(col, full[key])
    mask = (whole["scenario"] == "line") & (whole["controller"] == "kinematic")
    np.testing.assert_array_equal(full["iae_position"], whole.loc[mask, "iae_position"].to_numpy())
    with pytest.raises(KeyError):
        result.select("line", "nn", ("no such column",))


def test_bootstrap_does_not_depend_on_its_blocks():
    d = np.random.default_rng(0).normal(0.3, 1.0, 1001)
    ref = R._bootstrap_ci(d, np.random.default_rng(7), 300, budget=10 ** 9)  # one block
    for budget in (1, 1001, 5000, 123_456):
        assert R._bootstrap_ci(d, np.random.default_rng(7), 300, budget=budget) == ref
    # and it is the percentile bootstrap: the same resamples drawn one by one
    rng = np.random.default_rng(7)
    idx = rng.integers(0, d.size, size=(300, d.size))
    means = d[idx].mean(axis=1)
    assert ref == tuple(float(x) for x in np.percentile(means, [2.5, 97.5]))


def test_ecdf_steps_are_the_ecdf_at_chosen_ranks():
    v = np.sort(np.random.default_rng(1).lognormal(size=50_001))
    x, y = R.ecdf_steps(v, 60_000, points=1000)
    assert x.size == y.size <= 1000 and x[0] == v[0] and x[-1] == v[-1]
    assert y[-1] == pytest.approx(50_001 / 60_000) and np.all(np.diff(y) > 0)
    # each point is the exact ECDF at that value: rank / n
    ranks = np.searchsorted(v, x, side="right")
    np.testing.assert_array_equal(y, ranks / 60_000)
    # small curves keep every step
    x, y = R.ecdf_steps(v[:10], 10, points=1000)
    np.testing.assert_array_equal(x, v[:10])
    np.testing.assert_array_equal(y, np.arange(1, 11) / 10)
