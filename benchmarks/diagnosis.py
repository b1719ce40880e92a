"""The diagnosis bars of issue 13, measured: detection, false alarms, isolation, observer cost.

Traffic is lockstep traffic made in-process by :func:`rig.diagnosis.experiment_frames` (the
TCU core and the exciter's frames without a transport; see its docstring). Before the
figures, a sample is run over a python-can virtual bus with the real
:class:`rig.tcu.TcuRunner` (:func:`rig.excite.inprocess.lockstep_tcu`) and
:class:`rig.excite.Exciter` and compared tick by tick.

0. with ``--identify-temps T,...``: temperature-scheduled models of the default unit made
   into ``--models`` by ``rig identify --simulate`` at those oil temperatures (reused when
   they are there; seeds apart from every seed below);
1. calibration on healthy training runs: ``--train-passes`` passes of every suite family
   (``--train-s`` s) and validation preset at each ``--temps`` oil temperature
   (``--envelope validation``: the five validation presets at 40 C only, the envelope the
   shipped model was validated in);
2. false alarms over ``--healthy-hours`` of other healthy runs (other seeds), and the healthy
   residuals (rms, p99, bias) per family and oil temperature;
3. every fault kind (``--kinds``) at ``--scales`` of its significant magnitude on each
   validation preset and ``--fault-families`` at each ``--fault-temps``, onset at ``--onset``
   s: detected within 0.5 s, delay, isolated class, the peak statistic over its threshold.
   The kinds that leave a step unanswered (``drop``, ``corrupt``, ``delay``: a fault plan
   runs them in realtime only) run on realtime traffic, the others on lockstep traffic.
   With ``--observable`` each actuator fault's experiment also runs without the fault (same
   plant seed): the share of trials in which the fault moved ``P_Eff`` or ``P_Line`` (and
   each) by more than 0.1 bar within 0.5 s, whatever a detector makes of it;
4. the observer's per-frame cost with and without the bus monitor and detector, side by
   side over the same frames (best of ``--rounds``).

``--cache DIR`` keeps every simulated experiment (``.npz``, arrays only) for the next run.
Writes ``report.md``, ``report.json``, the calibration ``diagnosis.npz`` (for the ``--models``:
copy it into that directory and ``rig observe`` diagnoses with it) and PNG figures to ``--out``.

    .venv/bin/python benchmarks/diagnosis.py --models benchmarks/out/envelope-models \
        --identify-temps 20,40,60,90 --healthy-hours 5 --cache benchmarks/out/diagnosis-cache
    .venv/bin/python benchmarks/diagnosis.py --envelope validation --healthy-hours 1
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import itertools
import json
import os
import subprocess
import sys
import time
import zlib
from pathlib import Path

import can
import numpy as np
from tqdm import tqdm

import rig
from rig.campaign.faultplan import UNANSWERED
from rig.codec import Codec
from rig.diagnosis.detector import ACTIVITY_EDGES, DEFAULT_BASELINE, MARGIN
from rig.diagnosis.evaluate import calibrate_frames, diagnose_frames
from rig.diagnosis.report import DiagnosisReport, observable, plot_trace, score
from rig.diagnosis.traffic import experiment_frames
from rig.excite import Exciter
from rig.excite.inprocess import lockstep_tcu
from rig.faults import KINDS, FaultClass, FaultSpec
from rig.observer.models import CALIBRATION_FILE, load_observer
from rig.observer.offline import observe_frames
from rig.plant import Plant
from rig.profiles import build_profile
from rig.suite.families import FAMILIES
from rig.vocab import PRESSURE, STEP_S, TICK_SIGNALS, Clock

VALIDATION = ("mpc-slow", "mpc-step", "apc-slow", "apc-step", "combined")
#: Plant noise seeds: calibration traffic below 10,000 (its run index), healthy traffic
#: HEALTHY_SEED + the steps before it (below 2,000,000 for 5 h), a fault trial FAULT_SEED + a
#: hash of what it runs, and the identification campaign (``--identify-temps``, also its
#: training seed) IDENTIFY_SEED + i for its experiment i: held-out data stays held out.
HEALTHY_SEED = 10_000
FAULT_SEED = 3_000_000
IDENTIFY_SEED = 5_000_000
#: What ``--identify-temps`` wrote, beside the bands in ``--models`` (the cache's key).
IDENTIFY_STAMP = "identify.json"


def identify_models(models: Path, temps: list[float], seed: int = IDENTIFY_SEED) -> Path:
    """Temperature-scheduled models of the default unit in ``models`` (``oil<T>C`` bands), made
    by ``rig identify --simulate`` (its default recipe) at each of ``temps``; reused when
    ``models`` already holds them for the same temperatures, seed and rig version."""
    key = {"temps": temps, "seed": seed, "rig": rig.__version__}
    stamp = models / IDENTIFY_STAMP
    if stamp.is_file() and json.loads(stamp.read_text()) == key:
        print(f"identify: reusing the models in {models}", file=sys.stderr)
        return models
    command = [sys.executable, "-m", "rig", "identify", "--simulate", "-o", str(models)]
    command += [f"--oil-temp={t:g}" for t in temps]
    command += ["--seed", str(seed), "--no-baselines", "--no-progress"]
    print("identify: " + " ".join(command[1:]), file=sys.stderr)
    subprocess.run(command, check=True, env=os.environ)
    stamp.write_text(json.dumps(key) + "\n")
    return models


def magnitudes(kind, scales: list[float]) -> list[float]:
    """The magnitudes tried: ``scales`` of the significant one (factors: of its excess over 1)."""
    if kind.fixed:
        return [kind.significant]
    lo, hi = kind.limits
    out = []
    for s in scales:
        m = 1.0 + (kind.significant - 1.0) * s if kind.unit == "x" else kind.significant * s
        out.append(round(min(max(m, lo), hi), 4))
    return sorted(set(out))


def healthy_experiments(envelope: str, temps: list[float], duration: float, seed0: int):
    """``(name, profile, oil temperature)`` of healthy experiments, cycling through the envelope."""
    names = list(VALIDATION) if envelope == "validation" else [*FAMILIES, *VALIDATION]
    temps = [40.0] if envelope == "validation" else temps
    i = 0
    while True:
        for name in names:
            for temp in temps:
                yield f"{name}@{temp:g}C#{i}", experiment_profile(name, duration, seed0 + i), temp
        i += 1


def experiment_profile(name: str, duration: float, run_seed: int):
    """A suite family's profile (``duration`` s, ``run_seed``) or a validation preset's."""
    if name in FAMILIES:
        return FAMILIES[name].profile(duration, run_seed=run_seed)
    return build_profile(name, seed=run_seed)


class FrameCache:
    """Simulated traffic kept as ``.npz`` (arrays only, no pickle) under ``root``, so that no
    experiment is simulated twice across runs; ``root`` ``None``: nothing is kept."""

    def __init__(self, root: Path | None) -> None:
        self.root = root
        if root is not None:
            root.mkdir(parents=True, exist_ok=True)

    def frames(
        self,
        key: str,
        profile,
        faults=(),
        oil_temp_c: float = 40.0,
        seed: int | None = None,
        clock: Clock = Clock.LOCKSTEP,
    ) -> tuple[list[can.Message], list[dict]]:
        """:func:`experiment_frames` of these arguments (``key`` names the profile)."""
        faults = list(faults)
        name = f"{key}|{oil_temp_c:g}|{seed}|{[dataclasses.astuple(f) for f in faults]}"
        if clock != Clock.LOCKSTEP:
            name += f"|{clock}"
        path = None
        if self.root is not None:
            path = self.root / f"{hashlib.sha256(name.encode()).hexdigest()[:24]}.npz"
            if path.is_file():
                with np.load(path, allow_pickle=False) as data:
                    frames = [
                        can.Message(
                            timestamp=float(t),
                            arbitration_id=int(i),
                            data=bytes(d[:n]),
                            is_extended_id=False,
                        )
                        for t, i, n, d in zip(
                            data["ts"].tolist(),
                            data["ids"].tolist(),
                            data["dlc"],
                            data["data"],
                            strict=True,
                        )
                    ]
                    return frames, json.loads(str(data["records"]))
        frames, records = experiment_frames(
            profile, faults, oil_temp_c=oil_temp_c, seed=seed, clock=clock
        )
        if path is not None:
            data = np.zeros((len(frames), 8), dtype=np.uint8)
            for row, msg in zip(data, frames, strict=True):
                if msg.is_extended_id or msg.dlc > 8:
                    raise SystemExit(f"{key}: a frame the cache cannot keep: {msg}")
                row[: msg.dlc] = np.frombuffer(bytes(msg.data), dtype=np.uint8)
            tmp = path.with_suffix(".tmp.npz")
            np.savez(
                tmp,
                ts=np.array([m.timestamp for m in frames]),
                ids=np.array([m.arbitration_id for m in frames], dtype=np.uint32),
                dlc=np.array([m.dlc for m in frames], dtype=np.uint8),
                data=data,
                records=np.array(json.dumps(records, default=float)),
            )
            tmp.replace(path)
        return frames, records


def pressures(frames, codec: Codec) -> dict[int, tuple[float, float]]:
    """``Step_Tick`` -> ``(P_Eff, P_Line)`` of the ``TCU_Pressure`` frames among ``frames``."""
    pressure_id = codec.frame_id(PRESSURE)
    out = {}
    for msg in frames:
        if msg.arbitration_id == pressure_id:
            signals = codec.decode(msg).signals
            out[int(signals[TICK_SIGNALS[PRESSURE]])] = (
                float(signals["P_Eff"]),
                float(signals["P_Line"]),
            )
    return out


def residual_stats(diagnosis) -> dict[str, np.ndarray]:
    """The valid healthy residuals of one run: free-run and one-step, in bar."""
    valid = np.isfinite(diagnosis.free_run)
    return {"free": diagnosis.free_run[valid], "one": diagnosis.one_step[valid]}


def residual_table(residuals: dict[tuple[str, float], list[dict[str, np.ndarray]]]) -> list[dict]:
    """Per family and oil temperature: rms, p99 of |r| and bias of the free-run residual, and
    the one-step residual's rms and p99, over every healthy run."""
    rows = []
    for (family, temp), runs in sorted(residuals.items()):
        free = np.concatenate([r["free"] for r in runs])
        one = np.concatenate([r["one"] for r in runs])
        rows.append(
            {
                "family": family,
                "oil_c": temp,
                "hours": len(free) * STEP_S / 3600.0,
                "free_rms": float(np.sqrt(np.mean(free**2))),
                "free_p99": float(np.percentile(np.abs(free), 99)),
                "free_bias": float(np.mean(free)),
                "one_rms": float(np.sqrt(np.mean(one**2))),
                "one_p99": float(np.percentile(np.abs(one), 99)),
            }
        )
    return rows


def residual_markdown(rows: list[dict]) -> str:
    lines = [
        "| family | oil C | h | free-run rms | free-run p99 | free-run bias | one-step rms "
        "| one-step p99 |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    lines += [
        f"| {r['family']} | {r['oil_c']:g} | {r['hours']:.2f} | {r['free_rms']:.3f} "
        f"| {r['free_p99']:.3f} | {r['free_bias']:+.3f} | {r['one_rms']:.3f} | {r['one_p99']:.3f} |"
        for r in rows
    ]
    return "\n".join(lines) + "\n"


def bus_sample(model_codec: Codec, duration: float, seed: int) -> float:
    """Largest |P_Eff| difference by tick between the virtual-bus run and the in-process one."""
    profile = build_profile("apc-step", duration=duration)
    with (
        lockstep_tcu(Plant(seed=seed), "faults-bench") as (channel, _),
        can.Bus(interface="virtual", channel=channel) as host_bus,
        can.Bus(interface="virtual", channel=channel) as log_bus,
    ):
        Exciter(host_bus).run(profile, clock=Clock.LOCKSTEP, progress=False)
        received = []
        while (msg := log_bus.recv(0.0)) is not None:
            received.append(msg)
    bus_p = pressures(received, model_codec)
    local = pressures(experiment_frames(profile, seed=seed, codec=model_codec)[0], model_codec)
    if set(bus_p) != set(local):
        raise SystemExit(f"bus sample: {len(bus_p)} ticks over the bus, {len(local)} in-process")
    return max(abs(bus_p[k][0] - local[k][0]) for k in local)


def cost(frames, model, calibration, codec: Codec, rounds: int) -> dict[str, float]:
    """Per-frame seconds of the offline observer alone and with the detector, interleaved."""
    best_obs = best_diag = float("inf")
    n = len(frames)
    for _ in range(rounds):
        started = time.perf_counter()
        observe_frames(frames, model, codec)
        best_obs = min(best_obs, (time.perf_counter() - started) / n)
        started = time.perf_counter()
        diagnose_frames(frames, model, calibration, codec)
        best_diag = min(best_diag, (time.perf_counter() - started) / n)
    return {
        "observer_s_per_frame": best_obs,
        "with_diagnosis_s_per_frame": best_diag,
        "increase": best_diag / best_obs - 1.0,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", type=Path, default=Path(rig.__file__).parent / "models")
    parser.add_argument(
        "--identify-temps",
        help="first make temperature-scheduled models of the default unit at these oil "
        "temperatures (C, comma-separated) into --models with rig identify --simulate "
        "(reused when --models already holds them)",
    )
    parser.add_argument("--envelope", choices=("full", "validation"), default="full")
    parser.add_argument("--temps", default="20,40,60,90", help="oil temperatures (C)")
    parser.add_argument("--train-s", type=float, default=120.0, help="s per training family run")
    parser.add_argument(
        "--train-passes", type=int, default=2, help="passes over the envelope for calibration"
    )
    parser.add_argument(
        "--baseline-s",
        type=float,
        default=DEFAULT_BASELINE * STEP_S,
        help="the free-run test's baseline window (s; 0: test the residual's mean itself)",
    )
    parser.add_argument(
        "--thresholds",
        choices=("activity", "global", "bin"),
        default="activity",
        help="one per test and activity level (default), one per test, or per bin",
    )
    parser.add_argument(
        "--margin", type=float, default=MARGIN, help="thresholds over the largest healthy statistic"
    )
    parser.add_argument(
        "--activity-edges",
        default=",".join(f"{a:g}" for a in ACTIVITY_EDGES),
        help="bin edges of the model's pressure rate (bar per step, comma-separated; '' none)",
    )
    parser.add_argument("--healthy-hours", type=float, default=5.0)
    parser.add_argument("--healthy-s", type=float, default=120.0, help="s per healthy family run")
    parser.add_argument("--scales", default="0.5,1,2,4", help="of the significant magnitude")
    parser.add_argument(
        "--kinds",
        default=",".join(k.name for k in KINDS),
        help="fault kinds to inject (comma-separated; default: every kind)",
    )
    parser.add_argument("--onset", type=float, default=8.0, help="fault onset (s)")
    parser.add_argument(
        "--fault-families",
        default="walk,aprbs",
        help="suite families the faults also run on, beside the validation presets ('' none)",
    )
    parser.add_argument("--fault-s", type=float, default=20.0, help="s per faulty family run")
    parser.add_argument("--fault-temps", default="40,90", help="oil temperatures of the faults")
    parser.add_argument(
        "--observable",
        action="store_true",
        help="also run each actuator fault's experiment without the fault and report how often "
        "the fault moved P_Eff or P_Line by more than 0.1 bar within 0.5 s",
    )
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--bus-sample-s", type=float, default=10.0)
    parser.add_argument("--cache", type=Path, help="keep simulated traffic here (.npz) for reuse")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out/diagnosis"))
    args = parser.parse_args(argv)
    temps = [float(t) for t in args.temps.split(",")]
    fault_temps = [float(t) for t in args.fault_temps.split(",")]
    scales = [float(s) for s in args.scales.split(",")]
    fault_families = [f for f in args.fault_families.split(",") if f]
    by_name = {k.name: k for k in KINDS}
    unknown = sorted(set(args.kinds.split(",")) - set(by_name))
    if unknown:
        parser.error(f"--kinds: {', '.join(unknown)}: not a fault kind ({', '.join(by_name)})")
    kinds = [by_name[k] for k in args.kinds.split(",")]
    for family in fault_families:
        if family not in FAMILIES:
            parser.error(
                f"--fault-families: {family!r} is not a suite family ({', '.join(FAMILIES)})"
            )
    args.out.mkdir(parents=True, exist_ok=True)
    if args.identify_temps:
        identify_models(args.models, [float(t) for t in args.identify_temps.split(",")])
    cache = FrameCache(args.cache)
    codec = Codec()
    loaded = load_observer(args.models, calibration=False)
    model = loaded.model
    quiet = not sys.stderr.isatty()

    deviation = bus_sample(codec, args.bus_sample_s, seed=5)
    print(
        f"bus sample ({args.bus_sample_s:g} s, virtual bus vs in-process): max |dP_Eff| "
        f"{deviation:.4f} bar",
        file=sys.stderr,
    )

    names = list(VALIDATION) if args.envelope == "validation" else [*FAMILIES, *VALIDATION]
    n_train = args.train_passes * len(names) * (1 if args.envelope == "validation" else len(temps))
    training = []
    for name, profile, temp in tqdm(
        itertools.islice(healthy_experiments(args.envelope, temps, args.train_s, 0), n_train),
        total=n_train,
        desc="training",
        disable=quiet,
    ):
        key = f"train:{name}:{args.train_s:g}"
        training.append((name, cache.frames(key, profile, oil_temp_c=temp, seed=len(training))[0]))
    calibration = calibrate_frames(
        training,
        model,
        codec,
        model_sha256=loaded.fingerprint,
        baseline=round(args.baseline_s / STEP_S),
        per_bin=args.thresholds == "bin",
        per_activity=args.thresholds == "activity",
        activity=tuple(float(a) for a in args.activity_edges.split(",") if a),
        margin=args.margin,
    )
    del training
    calibration.save(args.out / CALIBRATION_FILE)
    print(
        f"calibration: {calibration.threshold_text()} over {calibration.training_hours:.2f} h",
        file=sys.stderr,
    )

    report = DiagnosisReport()
    residuals: dict[tuple[str, float], list[dict[str, np.ndarray]]] = {}
    alarms_by: dict[tuple[str, float], int] = {}
    healthy_steps = 0
    target = args.healthy_hours * 3600.0 / STEP_S
    bar = tqdm(total=round(args.healthy_hours * 3600), desc="healthy s", disable=quiet)
    plotted = False
    for name, profile, temp in healthy_experiments(args.envelope, temps, args.healthy_s, 500):
        if healthy_steps >= target:
            break
        key = f"healthy:{name}:{args.healthy_s:g}"
        frames, _ = cache.frames(key, profile, oil_temp_c=temp, seed=HEALTHY_SEED + healthy_steps)
        diagnosis = diagnose_frames(frames, model, calibration, codec, name)
        report.false_alarms += len(diagnosis.alarms)
        family = name.split("@")[0]
        residuals.setdefault((family, temp), []).append(residual_stats(diagnosis))
        alarms_by[(family, temp)] = alarms_by.get((family, temp), 0) + len(diagnosis.alarms)
        healthy_steps += len(profile.t)
        bar.update(round(len(profile.t) * STEP_S))
        if diagnosis.alarms and not plotted:
            plot_trace(diagnosis, args.out / "false_alarm.png", f"false alarm: {name}", None)
            plotted = True
    bar.close()
    report.healthy_hours = healthy_steps * STEP_S / 3600.0
    table = residual_table(residuals)
    for row in table:
        row["false_alarms"] = alarms_by[(row["family"], row["oil_c"])]

    experiments = [*VALIDATION, *fault_families]
    trials = [
        (k, m, e, t)
        for k in kinds
        for m in magnitudes(k, scales)
        for e in experiments
        for t in fault_temps
    ]
    for kind, magnitude, name, temp in tqdm(trials, desc="faults", disable=quiet):
        profile = experiment_profile(name, args.fault_s, 900)
        spec = FaultSpec(kind.name, onset=args.onset, magnitude=magnitude)
        seed = (
            FAULT_SEED + zlib.crc32(f"{kind.name}|{magnitude:g}|{name}|{temp:g}".encode()) % 10**6
        )
        clock = Clock.REALTIME if kind.name in UNANSWERED else Clock.LOCKSTEP
        frames, records = cache.frames(
            f"fault:{name}:{args.fault_s:g}",
            profile,
            [spec],
            oil_temp_c=temp,
            seed=seed,
            clock=clock,
        )
        diagnosis = diagnose_frames(frames, model, calibration, codec, name)
        label = f"{name}@{temp:g}C" + ("" if clock == Clock.LOCKSTEP else f" {clock}")
        trial = score(diagnosis, records[0], label)
        if args.observable and kind.fault_class is FaultClass.ACTUATOR:
            healthy, _ = cache.frames(
                f"fault:{name}:{args.fault_s:g}", profile, [], oil_temp_c=temp, seed=seed
            )
            eff, line = observable(
                pressures(frames, codec), pressures(healthy, codec), records[0]["onset_tick"]
            )
            trial = dataclasses.replace(trial, observable_eff=eff, observable_line=line)
        report.trials.append(trial)
        if name == "combined" and magnitude == kind.significant and temp == fault_temps[0]:
            plot_trace(
                diagnosis,
                args.out / f"fault_{kind.name}.png",
                f"{kind.name} {magnitude:g} {kind.unit} on {label}",
                records[0]["onset_tick"],
            )

    sample, _ = cache.frames("cost:combined", build_profile("combined"), seed=3)
    costs = cost(sample, model, calibration, codec, args.rounds)
    text = (
        f"# Diagnosis benchmark ({args.envelope} envelope, models {args.models})\n\n"
        f"Bus sample: max |dP_Eff| {deviation:.4f} bar between the virtual bus and in-process "
        f"traffic over {args.bus_sample_s:g} s.\n\n"
        f"Calibration: {calibration.training_hours:.2f} h of healthy training traffic, "
        f"{calibration.threshold_text()} (largest; thresholds "
        f"{args.thresholds}), activity bins "
        f"{calibration.activity_edges}, baseline window {calibration.w0} steps, frozen "
        f"measurement after {calibration.frozen_steps} identical values (0: off).\n\n"
        "Healthy residuals (bar) of the false-alarm traffic:\n\n"
        + residual_markdown(table)
        + "\n"
        + report.markdown()
        + f"\nOffline observer per frame {1e6 * costs['observer_s_per_frame']:.1f} us, with "
        f"the detector {1e6 * costs['with_diagnosis_s_per_frame']:.1f} us: "
        f"{100 * costs['increase']:+.0f} %\n"
    )
    (args.out / "report.md").write_text(text)
    (args.out / "report.json").write_text(
        json.dumps(
            {
                **report.as_dict(),
                "residuals": table,
                "cost": costs,
                "bus_sample_max_dp_bar": deviation,
                "envelope": args.envelope,
                "models": str(args.models),
                "argv": sys.argv[1:] if argv is None else argv,
            },
            indent=2,
            default=float,
        )
        + "\n"
    )
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
