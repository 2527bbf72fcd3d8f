"""The table readers go through pyarrow without pandas (app.ingest.tabular): they must see the columns pandas
would have given them — the same names for empty and repeated headers, the same index handling of Parquet
files written by ``DataFrame.to_parquet`` — so a file reads the same as it did through pandas."""

from __future__ import annotations

import io

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.ingest import read_trace
from app.ingest.tabular import _csv_names, _without_index

HEADER_WORDS = st.sampled_from(["", "a", "a.1", "b", "b.1", "a.2", "Unnamed: 1", "t_s", "x"])


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    st.lists(HEADER_WORDS, min_size=1, max_size=8).filter(lambda h: len(h) > 1 or h[0])
)  # "" alone: a blank line
def test_column_names_are_the_ones_pandas_gives_a_header(header):
    line = ",".join(header) + "\n" + ",".join("1" for _ in header) + "\n"
    expected = list(pd.read_csv(io.StringIO(line)).columns)
    assert _csv_names(header) == expected


def _parquet(frame: pd.DataFrame, **kwargs) -> pa.Table:
    buffer = io.BytesIO()
    frame.to_parquet(buffer, **kwargs)
    return pq.read_table(pa.BufferReader(buffer.getvalue()))


def _pandas_way(frame: pd.DataFrame, **kwargs) -> pd.DataFrame:
    buffer = io.BytesIO()
    frame.to_parquet(buffer, **kwargs)
    back = pd.read_parquet(io.BytesIO(buffer.getvalue()))
    return back.reset_index(drop=back.index.name is None)


@pytest.mark.parametrize(
    "frame",
    [
        pd.DataFrame({"speed_mps": [1.0, 2.0, 3.0]}, index=pd.Index([0.0, 0.1, 0.2], name="t_s")),
        pd.DataFrame({"t_s": [0.0, 0.1, 0.2], "speed_mps": [1.0, 2.0, 3.0]}),  # a RangeIndex: dropped
        pd.DataFrame(
            {"t_s": [0.0, 0.1], "speed_mps": [1.0, 2.0]}, index=[7, 9]
        ),  # unnamed stored index: dropped
    ],
    ids=["named-index", "range-index", "unnamed-index"],
)
def test_parquet_index_handling_matches_pandas(frame):
    expected = _pandas_way(frame)
    got = _without_index(_parquet(frame))
    assert got.column_names == list(expected.columns)
    for name in expected.columns:
        np.testing.assert_array_equal(got.column(name).to_numpy(), expected[name].to_numpy())


def test_a_parquet_trace_saved_with_its_time_index_reads_back():
    t = np.arange(0, 60, 0.1)
    frame = pd.DataFrame({"speed_mps": 10 + np.sin(t / 10)}, index=pd.Index(t, name="t_s"))
    buffer = io.BytesIO()
    frame.to_parquet(buffer)
    trace = read_trace(buffer.getvalue(), filename="trace.parquet")
    assert trace.meta.duration_s == pytest.approx(59.9, abs=0.11)
    assert trace.meta.distance_km * 1000 == pytest.approx(
        float(np.trapezoid(frame["speed_mps"], t)), rel=0.01
    )


def test_a_csv_with_missing_cells_reads_them_as_missing_not_bad():
    text = "t_s,speed_mps,rpm\n0,10,800\n1,NA,\n2,12,null\n3,13,900\n"
    trace = read_trace(text.encode(), filename="gaps.csv")
    assert not any("not a number" in p for p in trace.meta.problems)
