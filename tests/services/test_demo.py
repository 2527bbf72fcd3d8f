"""The demo fleet shows what the product does: eco-like synthetic drivers score green, the harsh one does not."""

from __future__ import annotations

from app.engine.pipeline import score_trip
from app.services.demo import SYNTHETIC_TRIPS, _synthetic_trace, synthetic_files


def test_harsh_demo_driver_gets_yellow_and_red_leaves_and_the_eco_like_one_green():
    harsh = score_trip(_synthetic_trace("urban", 102, "harsh"), "diesel_mpv")
    eco = score_trip(_synthetic_trace("urban", 101, "eco"), "diesel_mpv")
    assert harsh.totals["green"] == 0 and harsh.totals["red"] >= 1 and harsh.totals["unscored"] == 0
    assert eco.totals["green"] == len(eco.minutes) == 10
    assert harsh.totals["observed_l"] / harsh.totals["eco_l"] > 1.3


def test_synthetic_demo_files_are_made_once_and_reused(tmp_path):
    first = synthetic_files(tmp_path)
    assert [f.filename for f in first] == [name for name, *_ in SYNTHETIC_TRIPS]
    (tmp_path / first[0].filename).write_bytes(b"t_s,speed_mps\n0,1\n")  # a later run re-reads the cache
    assert synthetic_files(tmp_path)[0].data == b"t_s,speed_mps\n0,1\n"
