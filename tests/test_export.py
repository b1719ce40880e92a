"""rig export: the step table's alignment rules, and the CLI."""

from __future__ import annotations

import csv
import subprocess
import sys

import can
import numpy as np
import pytest

from rig.codec import Codec
from rig.export import step_table, write_csv


def _write(path, frames):
    with can.Logger(str(path)) as writer:
        for msg in frames:
            writer.on_message_received(msg)


def _at(msg: can.Message, t: float) -> can.Message:
    msg.timestamp = t
    return msg


def experiment_frames(codec: Codec, steps: int, answer_lag: int = 3):
    """Commands sent ahead of their answers and observer answers lagging by ``answer_lag`` steps,
    as a windowed lockstep run with a live observer records them; the tick wraps at 2**16."""
    frames, t = [], 0.0
    first = 65536 - steps // 2  # the ticks wrap half way
    for k in range(steps):
        tick = (first + k) % 65536
        t += 1e-4
        frames.append(
            _at(
                codec.encode(
                    "HIL_DutyCmd", {"PCSV_Duty": 10 + k % 20, "SOL_Duty": 100, "Cmd_Tick": tick}
                ),
                t,
            )
        )
        t += 1e-4
        frames.append(
            _at(
                codec.encode("TCU_Pressure", {"P_Eff": 0.01 * k, "P_Line": 8.0, "Step_Tick": tick}),
                t,
            )
        )
        if k >= answer_lag:
            t += 1e-4
            j = k - answer_lag
            frames.append(
                _at(
                    codec.encode(
                        "OBS_Pressure",
                        {
                            "Pred_Valid": 1,
                            "Sim_Valid": 1,
                            "P_Eff_Pred": 0.01 * j + 0.005,
                            "P_Eff_Sim": 0.01 * j,
                            "Residual": -0.001 * j,
                        },
                    ),
                    t,
                )
            )
        if k == steps // 3:
            t += 1e-4
            frames.append(
                _at(
                    codec.encode(
                        "TCU_Status", {"Plant_Time": 1.5, "Oil_Temp": 40, "Clock_Mode": 1}
                    ),
                    t,
                )
            )
    return frames


def test_lockstep_rows_commands_by_tick_answers_by_order_status_carried(tmp_path):
    codec = Codec()
    steps = 60
    frames = experiment_frames(codec, steps)
    bad = codec.encode("TCU_Pressure", {"P_Eff": 1.0, "P_Line": 8.0, "Step_Tick": 5})
    bad.data[0] ^= 0xFF  # CRC broken: counted, not a row
    frames.insert(10, _at(bad, frames[9].timestamp))
    frames.append(_at(can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=False), 1.0))
    path = tmp_path / "run.log"
    _write(path, frames)

    table = step_table(path)
    assert len(table) == steps and table.aligned_by == "tick" and table.rejected == 1
    assert np.array_equal(np.diff(table.step), np.ones(steps - 1))  # unwrapped across 65535 -> 0
    np.testing.assert_allclose(
        table.column("TCU_Pressure", "P_Eff"), 0.01 * np.arange(steps), atol=1e-9
    )
    np.testing.assert_allclose(table.column("HIL_DutyCmd", "PCSV_Duty"), 10 + np.arange(steps) % 20)
    sim = table.column("OBS_Pressure", "P_Eff_Sim")
    np.testing.assert_allclose(sim[: steps - 3], 0.01 * np.arange(steps - 3), atol=1e-9)
    assert np.isnan(sim[steps - 3 :]).all()  # never answered
    status = table.column("TCU_Status", "Plant_Time")
    assert np.isnan(status[: steps // 3 + 1]).all() and (status[steps // 3 + 1 :] == 1.5).all()


def test_realtime_rows_take_the_latest_command(tmp_path):
    codec = Codec()
    frames = []
    for k in range(20):  # one command every second step, its own tick sequence
        if k % 2 == 0:
            frames.append(
                _at(
                    codec.encode(
                        "HIL_DutyCmd", {"PCSV_Duty": 10 + k, "SOL_Duty": 50, "Cmd_Tick": 1000 + k}
                    ),
                    0.01 * k,
                )
            )
        frames.append(
            _at(
                codec.encode("TCU_Pressure", {"P_Eff": 1.0, "P_Line": 8.0, "Step_Tick": k}),
                0.01 * k + 0.005,
            )
        )
    path = tmp_path / "rt.log"
    _write(path, frames)
    table = step_table(path)
    assert table.aligned_by == "time"
    np.testing.assert_allclose(
        table.column("HIL_DutyCmd", "PCSV_Duty"), [10 + k - k % 2 for k in range(20)]
    )


def test_cli_writes_the_table_and_errors_are_one_line(tmp_path):
    codec = Codec()
    path = tmp_path / "run.log"
    _write(path, experiment_frames(codec, 30))
    out = tmp_path / "run.csv"
    done = subprocess.run(
        [sys.executable, "-m", "rig", "export", str(path), "-o", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 30 and float(rows[4]["TCU_Pressure.P_Eff"]) == pytest.approx(0.04)
    assert rows[-1]["OBS_Pressure.P_Eff_Sim"] == ""

    empty = tmp_path / "empty.log"
    empty.write_text("")
    done = subprocess.run(
        [sys.executable, "-m", "rig", "export", str(empty), "-o", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode != 0 and "Traceback" not in done.stderr
    assert done.stderr.strip().count("\n") == 0 and str(empty) in done.stderr


def test_the_tcus_clock_mode_decides_the_pairing(tmp_path):
    """A realtime log whose host and TCU ticks happen to coincide still pairs by time when
    TCU_Status says realtime (the tick heuristic alone would pair it by tick)."""
    codec = Codec()
    frames = [
        _at(codec.encode("TCU_Status", {"Plant_Time": 0.0, "Oil_Temp": 40, "Clock_Mode": 0}), 0.0)
    ]
    for k in range(20):
        frames.append(
            _at(
                codec.encode("TCU_Pressure", {"P_Eff": 1.0, "P_Line": 8.0, "Step_Tick": k}),
                0.01 * k + 0.001,
            )
        )
        frames.append(
            _at(
                codec.encode("HIL_DutyCmd", {"PCSV_Duty": 10 + k, "SOL_Duty": 50, "Cmd_Tick": k}),
                0.01 * k + 0.005,
            )
        )  # arrives after the TCU's step k: applied from step k+1
    path = tmp_path / "rt.log"
    _write(path, frames)
    table = step_table(path)
    assert table.aligned_by == "time"
    duty = table.column("HIL_DutyCmd", "PCSV_Duty")
    assert np.isnan(duty[0]) and np.allclose(duty[1:], 10 + np.arange(19))


def test_two_runs_in_one_log_are_numbered_as_segments(tmp_path):
    """Two lockstep runs recorded by one ``rig log``: the second's steps count from 0 again
    (not from 65536), and the CSV gains a segment column; a one-run log has none."""
    codec = Codec()
    first, second = experiment_frames(codec, 40), experiment_frames(codec, 30)
    for msg in second:
        msg.timestamp += 10.0
    path = tmp_path / "twice.log"
    _write(path, [*first, *second])
    table = step_table(path)
    assert len(table) == 70 and table.segments == 2
    assert list(table.segment) == [0] * 40 + [1] * 30
    assert table.step[40] == 65536 - 15 and np.array_equal(np.diff(table.step[40:]), np.ones(29))
    np.testing.assert_allclose(
        table.column("HIL_DutyCmd", "PCSV_Duty")[40:], 10 + np.arange(30) % 20
    )
    out = tmp_path / "twice.csv"
    done = subprocess.run(
        [sys.executable, "-m", "rig", "export", str(path), "-o", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    rows = list(csv.DictReader(out.open()))
    assert [r["segment"] for r in rows] == ["1"] * 40 + ["2"] * 30
    assert "2 runs" in done.stderr
    single = tmp_path / "once.log"
    _write(single, first)
    with write_csv(step_table(single), tmp_path / "o.csv").open() as handle:
        assert "segment" not in next(csv.reader(handle))


def _killed_mid_write(path, frames, tail: bytes | None = None):
    """``path`` as a recording killed while writing the record after ``frames`` leaves it:
    the records flushed so far (no footer), then half of the next record, or ``tail``."""
    from rig.logio import flush_writer, open_writer

    writer = open_writer(path)
    for msg in frames[:-1]:
        writer.on_message_received(msg)
    flush_writer(writer)
    whole = path.stat().st_size
    writer.on_message_received(frames[-1])
    flush_writer(writer)
    record = path.read_bytes()[whole:]
    writer.stop()
    torn = path.read_bytes()[:whole] + (record[: len(record) // 2] if tail is None else tail)
    path.write_bytes(torn)
    return len(record)


@pytest.mark.parametrize("suffix", [".log", ".asc", ".csv"])
@pytest.mark.parametrize("tail", [None, b"\0" * 4096], ids=["torn record", "NUL tail"])
def test_a_torn_last_record_is_dropped_with_a_warning(tmp_path, caplog, suffix, tail):
    """What a SIGKILL or a power cut leaves of a text log: the frames before it are exported."""
    codec = Codec()
    frames = experiment_frames(codec, 60)
    path = tmp_path / f"torn{suffix}"
    record = _killed_mid_write(path, frames, tail)
    whole = tmp_path / f"whole{suffix}"
    _write(whole, frames[:-1])
    expected = step_table(whole)
    with caplog.at_level("WARNING", logger="rig.log"):
        table = step_table(path, allow_torn_tail=True)
    assert len(table) == len(expected) > 0
    assert table.columns.keys() == expected.columns.keys()
    for name, values in expected.columns.items():
        np.testing.assert_array_equal(table.columns[name], values)
    (warning,) = [r.getMessage() for r in caplog.records if r.name == "rig.log"]
    dropped = len(tail) if tail is not None else record // 2
    assert warning == (
        f"{path}: its last {dropped} bytes are a torn record (no end of line, as a SIGKILL or a "
        f"power cut leaves): dropped; the {len(frames) - 1} frames before them are kept"
    )


def test_cli_exports_a_torn_log_with_one_warning_line(tmp_path):
    path = tmp_path / "killed.asc"
    _killed_mid_write(path, experiment_frames(Codec(), 60))
    out = tmp_path / "killed.csv"
    done = subprocess.run(
        [sys.executable, "-m", "rig", "export", str(path), "-o", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith(f"WARNING rig.log: {path}: its last ")
    assert lines[1].startswith(f"rig export: {out}: 60 steps")
