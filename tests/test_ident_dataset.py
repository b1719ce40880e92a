"""Logs to aligned arrays: decoding, pairing, kinds from sidecar or content, clear errors."""

import numpy as np
import pytest

from rig.codec import Codec
from rig.errors import LogFormatError
from rig.ident.dataset import (
    REALTIME_SETTLE_STEPS,
    classify,
    read_csv_columns,
    read_log,
    read_log_segments,
)
from rig.logio import open_writer, read_frames, write_sidecar

CODEC = Codec()


def write_log(
    path, pcsv, sol, p_eff, p_line=None, meta=None, skip_steps=(), corrupt=(), tick0=0, lag=0
):
    """A lockstep-style log: per step a HIL_DutyCmd, then its TCU_Pressure (``lag`` steps later)."""
    p_line = p_eff + 0.2 if p_line is None else p_line
    writer = open_writer(path)
    t = 100.0
    n = len(pcsv)
    for k in range(n + lag):
        if k < n:
            msg = CODEC.encode(
                "HIL_DutyCmd",
                {"PCSV_Duty": pcsv[k], "SOL_Duty": sol[k], "Cmd_Tick": (tick0 + k) % 65536},
            )
            msg.timestamp = t + 0.01 * k
            writer.on_message_received(msg)
        j = k - lag
        if 0 <= j < n and j not in skip_steps:
            msg = CODEC.encode(
                "TCU_Pressure",
                {"P_Eff": p_eff[j], "P_Line": p_line[j], "Step_Tick": (tick0 + j) % 65536},
            )
            msg.timestamp = t + 0.01 * k + 0.004
            if j in corrupt:
                msg.data[0] ^= 0xFF
            writer.on_message_received(msg)
    writer.stop()
    if meta is not None:
        write_sidecar(path, meta)
    return path


@pytest.fixture
def signals():
    rng = np.random.default_rng(0)
    n = 400
    sol = np.round(rng.uniform(20, 100, n), 2)
    return np.full(n, 10.0), sol, np.round(np.sin(np.arange(n) / 20) * 3 + 2, 3)


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".csv"])
def test_read_log_aligns_and_filters(tmp_path, signals, suffix):
    pcsv, sol, p = signals
    path = write_log(
        tmp_path / f"exp{suffix}",
        pcsv,
        sol,
        p,
        tick0=65400,
        meta={"experiment": {"preset": "apc-step", "profile": {"kind": "apc"}}},
    )
    rec = read_log(path)
    assert rec.name == "apc-step" and rec.kind == "apc" and rec.n == len(p)
    assert np.allclose(rec.pcsv_duty, pcsv)
    assert np.allclose(read_log(path, cutoff_hz=None).sol_duty, sol)
    assert np.allclose(rec.p_eff_raw, p, atol=1e-3)
    assert np.max(np.abs(rec.p_eff - p)) < 0.05  # 10 Hz zero-phase low-pass of a 0.16 Hz sine
    assert rec.meta["aligned_by"] == "tick"
    assert np.allclose(rec.inputs(), rec.sol_duty[:, None]) and rec.inputs("combined").shape == (
        len(p),
        2,
    )


def test_kind_from_content_without_sidecar(tmp_path, signals):
    pcsv, sol, p = signals
    rec = read_log(write_log(tmp_path / "a.log", pcsv, sol, p))
    assert rec.kind == "apc" and rec.name == "a" and not rec.is_training
    rec = read_log(
        write_log(tmp_path / "m.log", np.linspace(10, 30, len(p)), np.full(len(p), 100.0), p)
    )
    assert rec.kind == "mpc"
    assert classify(np.array([10.0, 20.0]), np.array([50.0, 60.0])) == "combined"


def test_bad_frames_are_skipped_but_counted(tmp_path, signals):
    pcsv, sol, p = signals
    path = write_log(tmp_path / "c.log", pcsv, sol, p, corrupt={0, 1, 2})
    rec = read_log(path)  # the corrupt leading steps are dropped
    assert rec.n == len(p) - 3 and rec.meta["e2e_rejected"] == 3


def test_gap_is_an_error(tmp_path, signals):
    pcsv, sol, p = signals
    path = write_log(tmp_path / "g.log", pcsv, sol, p, skip_steps={200, 201})
    with pytest.raises(
        LogFormatError, match=r"g\.log: gaps in TCU_Pressure: 2 missing steps, first after step 199"
    ):
        read_log(path)


def test_missing_messages_and_too_short(tmp_path, signals):
    pcsv, sol, p = signals
    path = tmp_path / "cmd_only.log"
    writer = open_writer(path)
    writer.on_message_received(
        CODEC.encode("HIL_DutyCmd", {"PCSV_Duty": 10, "SOL_Duty": 50, "Cmd_Tick": 0})
    )
    writer.stop()
    with pytest.raises(LogFormatError, match=r"cmd_only\.log: no valid TCU_Pressure"):
        read_log(path)
    short = write_log(tmp_path / "short.log", pcsv[:50], sol[:50], p[:50])
    with pytest.raises(LogFormatError, match=r"short\.log: only 50 aligned steps"):
        read_log(short)
    with pytest.raises(LogFormatError, match=r"nothere\.log"):
        read_log(tmp_path / "nothere.log")


def test_realtime_log_pairs_by_time(tmp_path, signals):
    pcsv, sol, p = signals
    # Realtime: the TCU's own step count differs from the command ticks.
    path = tmp_path / "rt.log"
    writer = open_writer(path)
    for k in range(len(p)):
        cmd = CODEC.encode("HIL_DutyCmd", {"PCSV_Duty": pcsv[k], "SOL_Duty": sol[k], "Cmd_Tick": k})
        cmd.timestamp = 10.0 + 0.01 * k
        writer.on_message_received(cmd)
        pr = CODEC.encode("TCU_Pressure", {"P_Eff": p[k], "P_Line": p[k], "Step_Tick": 5000 + k})
        pr.timestamp = 10.0 + 0.01 * k + 0.005
        writer.on_message_received(pr)
    writer.stop()
    rec = read_log(path, cutoff_hz=None)
    settle = REALTIME_SETTLE_STEPS  # the plant's start-up after the first command is left out
    assert rec.meta["aligned_by"] == "time" and np.allclose(rec.sol_duty, sol[settle:])


def test_csv_columns(tmp_path):
    path = tmp_path / "d.csv"
    path.write_text("a,b,y\n" + "".join(f"{i},{2 * i},{3 * i}\n" for i in range(30)) + "1,,\n")
    u, y = read_csv_columns(path, ["a", "b"], "y")
    assert u.shape == (30, 2) and y[-1] == 87
    from rig.errors import ConfigError

    with pytest.raises(ConfigError, match="no column 'z'"):
        read_csv_columns(path, ["z"], "y")


def test_failsafe_steps_inside_a_realtime_log_use_the_failsafe_duties(tmp_path, signals):
    """A sender that stalls past the TCU's timeout: those steps ran on the failsafe duties
    (from the sidecar's TCU configuration document, else the TCU's defaults); leading failsafe
    steps are trimmed."""
    pcsv, sol, p = signals
    path = tmp_path / "rt.log"
    writer = open_writer(path)
    stall = range(150, 160)
    for k in range(-5, len(p)):  # five power-up steps in failsafe before the first command
        if k >= 0 and k not in stall:
            cmd = CODEC.encode(
                "HIL_DutyCmd", {"PCSV_Duty": pcsv[k], "SOL_Duty": sol[k], "Cmd_Tick": k}
            )
            cmd.timestamp = 10.0 + 0.01 * k
            writer.on_message_received(cmd)
        failsafe = k < 0 or k in stall
        pr = CODEC.encode(
            "TCU_Pressure",
            {
                "P_Eff": p[max(k, 0)],
                "P_Line": 8.0,
                "Step_Tick": 5000 + k,
                "Failsafe_Active": int(failsafe),
                "Cmd_Timeout": int(failsafe),
            },
        )
        pr.timestamp = 10.0 + 0.01 * k + 0.005
        writer.on_message_received(pr)
    writer.stop()
    write_sidecar(path, {"tcu": {"config": {"failsafe_pcsv": 12.5, "failsafe_sol": 0.0}}})
    rec = read_log(path, cutoff_hz=None)
    settle = REALTIME_SETTLE_STEPS
    assert rec.n == len(p) - settle
    at = [k - settle for k in stall]
    assert np.allclose(rec.pcsv_duty[at], 12.5) and np.allclose(rec.sol_duty[at], 0.0)
    keep = [k for k in range(settle, len(p)) if k not in stall]
    assert np.allclose(rec.sol_duty[[k - settle for k in keep]], sol[keep])


def test_failsafe_duties_come_from_the_config_document_never_from_argv_words(tmp_path):
    from rig.ident.dataset import failsafe_duties
    from rig.tcu.core import TcuConfig

    assert failsafe_duties({}) == (TcuConfig.failsafe_pcsv, TcuConfig.failsafe_sol)
    assert failsafe_duties({"tcu": {"options": ["--seed", "3"]}}) == (10.0, 0.0)
    config = {"tcu": {"config": {"failsafe_pcsv": 20.0, "failsafe_sol": 5, "clock": "lockstep"}}}
    assert failsafe_duties(config) == (20.0, 5.0)
    # older sidecars: only the argv words; the duties are not guessed from them
    for options in (["--failsafe-pcsv", "12.5"], ["--failsafe-sol=3"]):
        with pytest.raises(LogFormatError, match=r"x\.log\.json: the TCU ran with --failsafe-"):
            failsafe_duties({"tcu": {"options": options}}, "x.log.json")
    with pytest.raises(LogFormatError, match=r"tcu\.config\.failsafe_sol is not a finite number"):
        failsafe_duties({"tcu": {"config": {"failsafe_sol": "nan"}}})


def test_a_realtime_log_with_old_failsafe_options_is_refused_in_one_line(tmp_path, signals):
    pcsv, sol, p = signals
    path = write_log(tmp_path / "old.log", pcsv, sol, p, meta={"tcu": {"options": []}})
    assert read_log(path).n == len(p)
    write_sidecar(path, {"tcu": {"options": ["--failsafe-pcsv", "12.5"]}})
    with pytest.raises(LogFormatError, match=r"old\.log\.json: the TCU ran with --failsafe-pcsv"):
        read_log(path)


def two_runs(path, first, second, gap_s=5.0):
    """Two lockstep experiments recorded by one ``rig log``: ticks from 0 again after a pause."""
    runs = []
    for k, (pcsv, sol, p) in enumerate((first, second)):
        part = write_log(path.with_name(f"part{k}.log"), pcsv, sol, p)
        frames = list(read_frames(part))
        if runs:
            shift = runs[-1].timestamp + gap_s - frames[0].timestamp
            for msg in frames:
                msg.timestamp += shift
        runs.extend(frames)
    writer = open_writer(path)
    for msg in runs:
        writer.on_message_received(msg)
    writer.stop()
    return path


def test_two_experiments_in_one_log_are_separate_segments(tmp_path, signals):
    """The TCU's tick restarting at 0 is a new run, not a wrap (numbered from 65536) or a gap."""
    pcsv, sol, p = signals
    first = (pcsv, sol, p)
    second = (np.full(300, 10.0), np.round(np.linspace(30, 90, 300), 2), np.linspace(1, 4, 300))
    path = two_runs(tmp_path / "twice.log", first, second)
    with pytest.raises(
        LogFormatError,
        match=r"twice\.log: 2 runs \(#1 at 0\.00 s, 400 steps; #2 at 8\.99 s, 300 steps\): "
        r"the TCU's Step_Tick restarts; "
        r"identification needs one experiment per log",
    ):
        read_log(path)
    records = read_log_segments(path, cutoff_hz=None)
    assert [r.name for r in records] == ["twice#1", "twice#2"]
    assert [r.n for r in records] == [400, 300]
    assert np.allclose(records[0].sol_duty, sol) and np.allclose(records[1].sol_duty, second[1])
    assert records[1].meta["segment"] == 2 and records[1].meta["segments"] == 2
    assert records[1].meta["t_start"] > records[0].meta["t_start"] + 4
    # a log of one run: the same single record either way
    one = write_log(tmp_path / "one.log", *first)
    (record,) = read_log_segments(one)
    assert record.name == "one" and np.array_equal(record.p_eff, read_log(one).p_eff)


def test_a_wrapping_tick_is_not_a_restart(tmp_path, signals):
    pcsv, sol, p = signals
    rec = read_log(write_log(tmp_path / "wrap.log", pcsv, sol, p, tick0=65500))
    assert rec.n == len(p)


def test_rejects_are_counted_the_same_way_as_export(tmp_path, signals):
    """One aligner, one count: a corrupt frame of any matrix message is one reject in both."""
    from rig.export import step_table

    pcsv, sol, p = signals
    frames = list(read_frames(write_log(tmp_path / "clean.log", pcsv, sol, p)))
    path = tmp_path / "r.log"
    answer = CODEC.encode(
        "OBS_Pressure",
        {"Pred_Valid": 1, "Sim_Valid": 1, "P_Eff_Pred": 1.0, "P_Eff_Sim": 1.0, "Residual": 0.0},
    )
    answer.data[0] ^= 0xFF
    answer.timestamp = frames[-1].timestamp
    writer = open_writer(path)
    for msg in [*frames, answer]:
        writer.on_message_received(msg)
    writer.stop()
    assert read_log(path).meta["e2e_rejected"] == step_table(path).rejected == 1
