"""From recorded CAN logs (or a CSV) to aligned, filtered arrays on the 10 ms step grid.

A log is decoded with the rig's codec (E2E-checked; bad frames are counted and
skipped). ``TCU_Pressure`` frames define the grid by their ``Step_Tick``; each step
is paired with the ``HIL_DutyCmd`` the TCU applied: the one whose ``Cmd_Tick``
equals the step (lockstep logs), otherwise the last command received before the
pressure frame (realtime logs). Leading and trailing steps without a command are
dropped; a missing step inside the record is a gap and an error. All the data,
duties and pressures, are low-passed at 10 Hz, zero-phase, as the paper did:
a duty step then has the bandwidth of the 10 Hz training excitation, instead
of an edge no training record contains.
"""

from __future__ import annotations

import bisect
import csv
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rig.codec import Codec, Unwrapper
from rig.errors import ConfigError, E2EError, LogFormatError
from rig.export import pairs_by_tick
from rig.ident.filtering import PAPER_CUTOFF_HZ, lowpass
from rig.logio import read_frames, read_sidecar
from rig.profiles import PRESETS
from rig.profiles.presets import HOLD_TOLERANCE, PCSV_HOLD, SOL_HOLD

log = logging.getLogger(__name__)

STEP_S = 0.01
COMMAND, PRESSURE = "HIL_DutyCmd", "TCU_Pressure"
#: Fewest aligned steps a log must have (1 s at 10 ms).
MIN_STEPS = 100
#: Realtime logs: steps after the first command left out as the plant's start-up (1 s).
REALTIME_SETTLE_STEPS = 100
KINDS = ("mpc", "apc", "combined")


@dataclass
class Record:
    """One experiment on the step grid: filtered duties (%) and pressures (bar), and the raw P_eff."""

    name: str
    kind: str
    source: str
    pcsv_duty: np.ndarray
    sol_duty: np.ndarray
    p_eff: np.ndarray
    p_line: np.ndarray
    p_eff_raw: np.ndarray
    dt: float = STEP_S
    meta: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.p_eff)

    @property
    def is_training(self) -> bool:
        return self.name.endswith("-id")

    def inputs(self, kind: str | None = None) -> np.ndarray:
        """Inputs for a model of ``kind``: PCSV (mpc), SOL (apc), or both (combined)."""
        kind = kind or self.kind
        if kind == "mpc":
            return self.pcsv_duty[:, None]
        if kind == "apc":
            return self.sol_duty[:, None]
        return np.column_stack([self.pcsv_duty, self.sol_duty])


def classify(pcsv: np.ndarray, sol: np.ndarray) -> str:
    """``mpc`` if SOL is held at 100 %, ``apc`` if PCSV is held at 10 %, else ``combined``."""
    if np.all(np.abs(sol - SOL_HOLD) <= HOLD_TOLERANCE):
        return "mpc"
    if np.all(np.abs(pcsv - PCSV_HOLD) <= HOLD_TOLERANCE):
        return "apc"
    return "combined"


def _preset_of(meta: dict) -> tuple[str | None, str | None]:
    experiment = meta.get("experiment") or {}
    name = experiment.get("preset") if isinstance(experiment, dict) else None
    profile = experiment.get("profile") if isinstance(experiment, dict) else None
    kind = profile.get("kind") if isinstance(profile, dict) else None
    if kind is None and name in PRESETS:
        kind = PRESETS[name].kind
    return name, kind if kind in KINDS else None


def read_log(
    path: str | Path,
    codec: Codec | None = None,
    cutoff_hz: float | None = PAPER_CUTOFF_HZ,
    min_steps: int = MIN_STEPS,
) -> Record:
    """Decode, align and filter one log; :class:`LogFormatError` names the file and what is wrong."""
    path = Path(path)
    codec = codec or Codec()
    cmd_id, p_id, status_id = (
        codec.frame_id(COMMAND),
        codec.frame_id(PRESSURE),
        codec.frame_id("TCU_Status"),
    )
    clock_modes: list[int] = []
    cmd_ticks, cmd_times, cmd_values = [], [], []
    steps: dict[int, tuple[float, float, float, bool]] = {}
    unwrap_cmd, unwrap_step = Unwrapper(16), Unwrapper(16)
    bad = 0
    for msg in read_frames(path):
        if msg.arbitration_id not in (cmd_id, p_id, status_id) or msg.is_extended_id:
            continue
        try:
            frame = codec.decode(msg)
        except E2EError:
            bad += 1
            continue
        s = frame.signals
        if frame.name == "TCU_Status":
            clock_modes.append(int(s["Clock_Mode"]))
        elif frame.name == COMMAND:
            cmd_ticks.append(unwrap_cmd.unwrap(s["Cmd_Tick"]))
            cmd_times.append(frame.timestamp)
            cmd_values.append((float(s["PCSV_Duty"]), float(s["SOL_Duty"])))
        else:
            failsafe = bool(s.get("Failsafe_Active", 0))
            steps[unwrap_step.unwrap(s["Step_Tick"])] = (
                frame.timestamp,
                float(s["P_Eff"]),
                float(s["P_Line"]),
                failsafe,
            )
    missing = [name for name, got in ((COMMAND, cmd_ticks), (PRESSURE, steps)) if not got]
    if missing:
        raise LogFormatError(
            f"{path}: no valid {' and no '.join(missing)} frames"
            + (f" ({bad} frames failed their E2E check)" if bad else "")
        )
    ticks = sorted(steps)
    meta = read_sidecar(path)
    failsafe_u = failsafe_duties(meta)
    by_tick = dict(zip(cmd_ticks, cmd_values))
    lockstep = pairs_by_tick(ticks, set(by_tick), clock_modes)
    paired = []
    for tick in ticks:
        t, p_eff, p_line, failsafe = steps[tick]
        if lockstep:
            u = by_tick.get(tick)
        else:
            i = bisect.bisect_right(cmd_times, t) - 1
            u = cmd_values[i] if i >= 0 else None
        paired.append((tick, None if failsafe else u, p_eff, p_line))
    # Trim leading and trailing steps without an applied command.
    first = next((i for i, p in enumerate(paired) if p[1] is not None), None)
    if first is None:
        raise LogFormatError(
            f"{path}: no TCU_Pressure step matches a HIL_DutyCmd (no command was applied)"
        )
    last = max(i for i, p in enumerate(paired) if p[1] is not None)
    if not lockstep:
        # A realtime TCU idles in failsafe until the first command; the plant's response to
        # leaving it is start-up, not the experiment (lockstep TCUs start settled instead).
        first += REALTIME_SETTLE_STEPS
    # Inside the experiment, a failsafe step ran on the TCU's failsafe duties: that was its input.
    paired = [
        (tick, failsafe_u if steps[tick][3] else u, p_eff, p_line)
        for tick, u, p_eff, p_line in paired[first : last + 1]
    ]
    unpaired = [p[0] for p in paired if p[1] is None]
    if unpaired:
        raise LogFormatError(
            f"{path}: {len(unpaired)} steps without an applied command (lost HIL_DutyCmd), "
            f"first at step {unpaired[0]}"
        )
    tick_arr = np.array([p[0] for p in paired])
    jumps = np.flatnonzero(np.diff(tick_arr) != 1)
    if len(jumps):
        lost = int(np.sum(np.diff(tick_arr)[jumps] - 1))
        raise LogFormatError(
            f"{path}: gaps in TCU_Pressure: {lost} missing steps, first after step "
            f"{int(tick_arr[jumps[0]])}"
        )
    if len(paired) < min_steps:
        raise LogFormatError(
            f"{path}: only {len(paired)} aligned steps, at least {min_steps} are needed"
        )
    if bad:
        log.warning("%s: %d frames failed their E2E check and were skipped", path, bad)
    u = np.array([p[1] for p in paired])
    p_eff = np.array([p[2] for p in paired])
    p_line = np.array([p[3] for p in paired])
    in_failsafe = sum(steps[p[0]][3] for p in paired)
    if in_failsafe:
        log.warning(
            "%s: %d steps ran on the TCU's failsafe duties (PCSV %g %%, SOL %g %%): used as their input",
            path,
            in_failsafe,
            *failsafe_u,
        )
    return _record(
        path.stem,
        str(path),
        u[:, 0],
        u[:, 1],
        p_eff,
        p_line,
        meta,
        cutoff_hz,
        extra={"e2e_rejected": bad, "aligned_by": "tick" if lockstep else "time"},
    )


def failsafe_duties(meta: dict) -> tuple[float, float]:
    """The (PCSV, SOL) duties the TCU applied in failsafe: its defaults, or the options in the sidecar."""
    from rig.tcu.core import TcuConfig

    duties = {"--failsafe-pcsv": TcuConfig.failsafe_pcsv, "--failsafe-sol": TcuConfig.failsafe_sol}
    options = list((meta.get("tcu") or {}).get("options") or [])
    for flag, value in zip(options, options[1:]):
        if flag in duties:
            duties[flag] = float(value)
    return duties["--failsafe-pcsv"], duties["--failsafe-sol"]


def _record(
    stem: str, source: str, pcsv, sol, p_eff, p_line, meta: dict, cutoff_hz, extra=None
) -> Record:
    preset, kind = _preset_of(meta)
    content_kind = classify(pcsv, sol)
    if kind is not None and kind != content_kind:
        log.warning(
            "%s: sidecar says %s, content looks like %s; using the sidecar",
            source,
            kind,
            content_kind,
        )
    filt = (lambda x: lowpass(x, STEP_S, cutoff_hz)) if cutoff_hz else (lambda x: x)
    info = {"preset": preset, "n": len(p_eff), "cutoff_hz": cutoff_hz, **(extra or {})}
    return Record(
        preset or stem,
        kind or content_kind,
        source,
        filt(np.asarray(pcsv, float)),
        filt(np.asarray(sol, float)),
        filt(np.asarray(p_eff, float)),
        filt(np.asarray(p_line, float)),
        np.asarray(p_eff, float),
        STEP_S,
        info,
    )


def record_from_arrays(
    name: str,
    pcsv,
    sol,
    p_eff,
    p_line=None,
    kind: str | None = None,
    cutoff_hz: float | None = PAPER_CUTOFF_HZ,
) -> Record:
    """A record from simulated or otherwise obtained arrays on the 10 ms grid."""
    p_line = p_eff if p_line is None else p_line
    meta = {"experiment": {"preset": name, "profile": {"kind": kind}}} if kind else {}
    return _record(name, name, pcsv, sol, p_eff, p_line, meta, cutoff_hz)


def read_csv_columns(
    path: str | Path, u_cols: list[str], y_col: str
) -> tuple[np.ndarray, np.ndarray]:
    """Columns ``u_cols`` (N, n_u) and ``y_col`` (N,) of a CSV with a header row; empty cells end a column."""
    path = Path(path)
    try:
        with path.open(newline="") as file:
            reader = csv.DictReader(file)
            header = reader.fieldnames or []
            missing = [c for c in [*u_cols, y_col] if c not in header]
            if missing:
                raise ConfigError(
                    f"{path}: no column {', '.join(map(repr, missing))}; columns: {', '.join(header)}"
                )
            rows = []
            for line, row in enumerate(reader, start=2):
                cells = [row[c] for c in [*u_cols, y_col]]
                if any(c is None or c.strip() == "" for c in cells):
                    continue
                try:
                    rows.append([float(c) for c in cells])
                except ValueError:
                    raise ConfigError(f"{path}: line {line}: not a number in {cells}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a CSV text file (not UTF-8)") from None
    except csv.Error as exc:
        raise ConfigError(f"{path}: not a valid CSV: {exc}") from None
    if len(rows) < MIN_STEPS // 10:
        raise ConfigError(f"{path}: only {len(rows)} complete rows")
    data = np.array(rows)
    return data[:, :-1], data[:, -1]
