"""A flood of 100,000 random frames at rig tcu, rig log and rig observe at once (flood.py).

Each daemon keeps running, answers valid traffic afterwards and counts exactly what
the flood held: ``TCU_CmdStats`` and the TCU's exit summary, the observer's
``OBS_Status`` and exit summary, and the logger's file (every frame the hub relayed,
the flood in order).
"""

from __future__ import annotations

import re

import pytest
from benchmark_scripts import load_benchmark

pytestmark = pytest.mark.slow

flood = load_benchmark("flood")

FRAMES = 100_000


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    return flood.run_flood(tmp_path_factory.mktemp("flood"), FRAMES, seed=1, timeout=120.0)


def test_flood_holds_every_kind_of_bad_frame(result):
    kinds = result.plan.kinds
    assert sum(kinds.values()) == FRAMES
    assert set(kinds) == {
        "foreign",
        "extended",
        "error",
        "short",
        "remote",
        "bad_crc",
        "range",
        "random_counter",
    }
    assert min(kinds.values()) > 500


def test_every_daemon_survives_and_stops_cleanly(result):
    assert result.daemons_alive_after_flood == {
        "rig tcu": True,
        "rig observe": True,
        "rig log": True,
    }
    assert (result.tcu_code, result.observer_code, result.logger_code) == (0, 0, 0)
    assert set(result.done_s) == {"rig tcu", "rig observe", "rig log"}


def test_tcu_counts_every_reject_and_answers_afterwards(result):
    assert (
        result.cmd_stats == result.cmd_stats_expected
    )  # TCU_CmdStats on the bus (wrapping counts)
    expected = result.plan.tcu
    summary = re.search(
        r"commands accepted (\d+), rejected \d+ \(crc (\d+), dlc (\d+), range (\d+), "
        r"counter repeated (\d+), counter jumped (\d+), tick already answered (\d+)\), "
        r"counter gaps (\d+)",
        result.tcu_summary,
    )
    assert summary, result.tcu_summary
    accepted, crc, dlc, value_range, repeated, jumped, stale, skipped = map(int, summary.groups())
    assert accepted == expected["Cmd_Accepted"] + result.probes  # unwrapped, from its exit summary
    assert (crc, dlc, value_range) == (
        expected["Rej_CRC"],
        expected["Rej_DLC"],
        expected["Rej_Range"],
    )
    assert repeated + jumped + stale + skipped == expected["Rej_Counter"]


def test_observer_counts_every_reject_and_answers_afterwards(result):
    # one OBS_Pressure for every valid TCU_Pressure, during the flood and after it
    assert result.obs_pressure_frames == result.obs_pressure_expected
    counts, expected = result.observer_counts, result.plan.observer
    for reason in ("crc", "dlc", "range"):
        assert counts.get(reason, 0) == expected[reason], reason
    # repeated counters: at most those of the flood (the observer re-synchronises after 50 ms
    # of silence)
    assert counts.get("counter", 0) <= expected["counter"]
    assert counts["processed"] + counts["rejected"] == result.observer_inputs_logged
    assert result.obs_status["Frames_Processed"] == counts["processed"] % (1 << 16)
    assert result.obs_status["Frames_Rejected"] == counts["rejected"] % (1 << 8)


def test_logger_records_every_frame_the_hub_relayed(result):
    assert result.logger_said == result.frames_in_log == result.hub_relayed
    assert result.hub_relayed > FRAMES
    assert result.flood_in_log_in_order
