"""From recorded CAN logs (or a CSV) to aligned, filtered arrays on the 10 ms step grid.

A log is put on the step grid by the rig's one log aligner,
:func:`rig.export.align.align_log` (E2E-checked; bad frames are counted and skipped;
each ``TCU_Pressure`` step paired with the ``HIL_DutyCmd`` the TCU applied, by tick in
lockstep logs, by time in realtime ones; runs of a log that holds several as
segments). Leading and trailing steps without a command are dropped; a missing step
inside the record is a gap and an error. The failsafe duties come from the TCU's
configuration document in the sidecar (``tcu.config``). All the data,
duties and pressures, are low-passed at 10 Hz, zero-phase, as the paper did:
a duty step then has the bandwidth of the 10 Hz training excitation, instead
of an edge no training record contains.
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rig.codec import Codec
from rig.errors import ConfigError, LogFormatError
from rig.export.align import AlignedLog, Segment, align_log, describe_segments
from rig.ident.filtering import PAPER_CUTOFF_HZ, lowpass
from rig.logio import read_sidecar, sidecar_path
from rig.profiles import PRESETS
from rig.profiles.presets import HOLD_TOLERANCE, PCSV_HOLD, SOL_HOLD
from rig.vocab import COMMAND, PRESSURE, STATUS, STEP_S, RecordKind

log = logging.getLogger(__name__)

#: Fewest aligned steps a log must have (1 s at 10 ms).
MIN_STEPS = 100
#: Realtime logs: steps after the first command left out as the plant's start-up (1 s).
REALTIME_SETTLE_STEPS = 100


@dataclass
class Record:
    """One experiment on the step grid: filtered duties (%), pressures (bar), and the raw P_eff."""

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
    def preset(self) -> str:
        """The record's name without its run (``#k``) or oil temperature (``@<T>C``) suffix."""
        return self.name.split("@")[0].split("#")[0]

    @property
    def is_training(self) -> bool:
        """Named as a training set: ``<preset>-id``, also with a run or temperature suffix."""
        return self.preset.endswith("-id")

    def inputs(self, kind: str | None = None) -> np.ndarray:
        """Inputs for a model of ``kind``: PCSV (mpc), SOL (apc), or both (combined)."""
        kind = kind or self.kind
        if kind == RecordKind.MPC:
            return self.pcsv_duty[:, None]
        if kind == RecordKind.APC:
            return self.sol_duty[:, None]
        return np.column_stack([self.pcsv_duty, self.sol_duty])


def classify(pcsv: np.ndarray, sol: np.ndarray) -> str:
    """``mpc`` if SOL is held at 100 %, ``apc`` if PCSV is held at 10 %, else ``combined``."""
    if np.all(np.abs(sol - SOL_HOLD) <= HOLD_TOLERANCE):
        return RecordKind.MPC
    if np.all(np.abs(pcsv - PCSV_HOLD) <= HOLD_TOLERANCE):
        return RecordKind.APC
    return RecordKind.COMBINED


def _preset_of(meta: dict) -> tuple[str | None, str | None]:
    experiment = meta.get("experiment") or {}
    name = experiment.get("preset") if isinstance(experiment, dict) else None
    profile = experiment.get("profile") if isinstance(experiment, dict) else None
    kind = profile.get("kind") if isinstance(profile, dict) else None
    if kind is None and name in PRESETS:
        kind = PRESETS[name].kind
    known = kind in {k.value for k in RecordKind}
    return name, RecordKind(kind) if known else None


def read_log(
    path: str | Path,
    codec: Codec | None = None,
    cutoff_hz: float | None = PAPER_CUTOFF_HZ,
    min_steps: int = MIN_STEPS,
) -> Record:
    """Decode, align and filter a log of one experiment.

    :class:`LogFormatError` names the file and what is wrong; a log of several runs
    (see :func:`read_log_segments`) is refused naming where each run starts.
    """
    path = Path(path)
    aligned = _aligned(path, codec)
    if len(aligned.segments) > 1:
        raise LogFormatError(
            f"{path}: {describe_segments(aligned)}: the TCU's Step_Tick restarts; "
            "identification needs one experiment per log"
        )
    return _segment_record(path, aligned, aligned.segments[0], cutoff_hz, min_steps)


def read_log_segments(
    path: str | Path,
    codec: Codec | None = None,
    cutoff_hz: float | None = PAPER_CUTOFF_HZ,
    min_steps: int = MIN_STEPS,
) -> list[Record]:
    """One :class:`Record` per run of the log (segments, see :mod:`rig.export.align`).

    A log of one run gives the same single record as :func:`read_log`. With several,
    record ``k`` (from 1) is named ``"<name>#k"`` and its ``meta`` holds ``segment`` (k),
    ``segments`` (their number) and ``t_start`` (s). Each run must pass the checks of
    :func:`read_log` on its own; the error names the run.
    """
    path = Path(path)
    aligned = _aligned(path, codec)
    if len(aligned.segments) == 1:
        return [_segment_record(path, aligned, aligned.segments[0], cutoff_hz, min_steps)]
    return [
        _segment_record(path, aligned, segment, cutoff_hz, min_steps)
        for segment in aligned.segments
    ]


def _aligned(path: Path, codec: Codec | None) -> AlignedLog:
    aligned = align_log(path, codec)
    missing = [
        name for name, got in ((COMMAND, aligned.commands), (PRESSURE, aligned.rows)) if not got
    ]
    if missing:
        raise LogFormatError(
            f"{path}: no valid {' and no '.join(missing)} frames"
            + (f" ({aligned.rejected} frames failed their E2E check)" if aligned.rejected else "")
        )
    return aligned


def _segment_record(
    path: Path,
    aligned: AlignedLog,
    segment: Segment,
    cutoff_hz: float | None,
    min_steps: int,
) -> Record:
    several = len(aligned.segments) > 1
    where = f"{path} (run #{segment.index + 1})" if several else str(path)
    rows = aligned.rows[segment.start : segment.stop]
    lockstep = aligned.lockstep
    meta = read_sidecar(path)
    failsafe_u = failsafe_duties(meta, sidecar_path(path))
    paired: list[tuple[int, tuple[float, float] | None, float, float]] = []
    for row in rows:
        failsafe = bool(row.pressure.get("Failsafe_Active", 0))
        command = row.command
        u = None if failsafe or command is None else _duties(command)
        paired.append((row.step, u, float(row.pressure["P_Eff"]), float(row.pressure["P_Line"])))
    in_failsafe_at = {row.step for row in rows if bool(row.pressure.get("Failsafe_Active", 0))}
    # Trim leading and trailing steps without an applied command.
    first = next((i for i, p in enumerate(paired) if p[1] is not None), None)
    if first is None:
        raise LogFormatError(
            f"{where}: no TCU_Pressure step matches a HIL_DutyCmd (no command was applied)"
        )
    last = max(i for i, p in enumerate(paired) if p[1] is not None)
    if not lockstep:
        # A realtime TCU idles in failsafe until the first command; the plant's response to
        # leaving it is start-up, not the experiment (lockstep TCUs start settled instead).
        first += REALTIME_SETTLE_STEPS
    # Inside the experiment, a failsafe step ran on the TCU's failsafe duties: that was its input.
    paired = [
        (tick, failsafe_u if tick in in_failsafe_at else u, p_eff, p_line)
        for tick, u, p_eff, p_line in paired[first : last + 1]
    ]
    unpaired = [p[0] for p in paired if p[1] is None]
    if unpaired:
        raise LogFormatError(
            f"{where}: {len(unpaired)} steps without an applied command (lost HIL_DutyCmd), "
            f"first at step {unpaired[0]}"
        )
    tick_arr = np.array([p[0] for p in paired])
    jumps = np.flatnonzero(np.diff(tick_arr) != 1)
    if len(jumps):
        lost = int(np.sum(np.diff(tick_arr)[jumps] - 1))
        raise LogFormatError(
            f"{where}: gaps in TCU_Pressure: {lost} missing steps, first after step "
            f"{int(tick_arr[jumps[0]])}"
        )
    if len(paired) < min_steps:
        raise LogFormatError(
            f"{where}: only {len(paired)} aligned steps, at least {min_steps} are needed"
        )
    if aligned.rejected:
        log.warning("%s: %d frames failed their E2E check and were skipped", path, aligned.rejected)
    duties = np.array([p[1] for p in paired])
    p_eff = np.array([p[2] for p in paired])
    p_line = np.array([p[3] for p in paired])
    in_failsafe = sum(p[0] in in_failsafe_at for p in paired)
    if in_failsafe:
        log.warning(
            "%s: %d steps ran on the TCU's failsafe duties (PCSV %g %%, SOL %g %%): "
            "used as their input",
            where,
            in_failsafe,
            *failsafe_u,
        )
    extra: dict[str, Any] = {"e2e_rejected": aligned.rejected, "aligned_by": aligned.aligned_by}
    oil = [float(row.carried[STATUS]["Oil_Temp"]) for row in rows if STATUS in row.carried]
    if oil:  # the temperature the TCU reported over the run
        extra["oil_temp_c"] = float(np.median(oil))
    if several:
        extra.update(
            segment=segment.index + 1, segments=len(aligned.segments), t_start=segment.t_start
        )
    record = _record(
        path.stem,
        str(path),
        duties[:, 0],
        duties[:, 1],
        p_eff,
        p_line,
        meta,
        cutoff_hz,
        extra=extra,
    )
    if several:
        record.name = f"{record.name}#{segment.index + 1}"
    return record


def _duties(command: dict[str, Any]) -> tuple[float, float]:
    return float(command["PCSV_Duty"]), float(command["SOL_Duty"])


#: The TCU configuration's fields that give the duties applied in failsafe.
FAILSAFE_FIELDS = ("failsafe_pcsv", "failsafe_sol")
#: The command-line flags an older campaign saved as words in ``tcu.options``.
_FAILSAFE_FLAGS = ("--failsafe-pcsv", "--failsafe-sol")


def failsafe_duties(meta: dict, source: str | Path = "sidecar") -> tuple[float, float]:
    """The (PCSV, SOL) duties the TCU applied in failsafe, from the sidecar's TCU configuration
    document ``meta["tcu"]["config"]``, else :class:`rig.tcu.core.TcuConfig`'s defaults.

    A sidecar that has only the TCU's command-line words (``meta["tcu"]["options"]``, older
    campaigns) naming a failsafe flag is refused: its duties are not guessed from argv.
    A field that is not a finite number is refused naming it.
    """
    from rig.tcu.core import TcuConfig

    tcu = meta.get("tcu") or {}
    if not isinstance(tcu, dict):
        tcu = {}
    config = tcu.get("config")
    where = str(source)
    if config is None:
        options = tcu.get("options") or []
        flagged = [word for word in map(str, options) if word.split("=", 1)[0] in _FAILSAFE_FLAGS]
        if flagged:
            raise LogFormatError(
                f"{where}: the TCU ran with {flagged[0].split('=', 1)[0]}, recorded only as "
                "command-line words (tcu.options); its failsafe duties need tcu.config "
                "(record the log again with this rig version)"
            )
        return TcuConfig.failsafe_pcsv, TcuConfig.failsafe_sol
    if not isinstance(config, dict):
        raise LogFormatError(f"{where}: tcu.config is not a JSON object")
    duties = []
    for name in FAILSAFE_FIELDS:
        value = config.get(name, getattr(TcuConfig, name))
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
            raise LogFormatError(f"{where}: tcu.config.{name} is not a finite number: {value!r}")
        duties.append(float(value))
    return duties[0], duties[1]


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
    """Columns ``u_cols`` (N, n_u) and ``y_col`` (N,) of a CSV with a header row; rows with an
    empty cell are left out."""
    path = Path(path)
    try:
        with path.open(newline="") as file:
            reader = csv.DictReader(file)
            header = reader.fieldnames or []
            missing = [c for c in [*u_cols, y_col] if c not in header]
            if missing:
                raise ConfigError(
                    f"{path}: no column {', '.join(map(repr, missing))}; "
                    f"columns: {', '.join(header)}"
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
