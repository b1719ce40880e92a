"""The diagnosis bars of issue 13, measured: detection, false alarms, isolation, observer cost.

Traffic is lockstep traffic made in-process by :func:`rig.diagnosis.lockstep_frames` (the
TCU core and the exciter's frames without a transport; see its docstring). Before the
figures, a sample is run over a python-can virtual bus with the real
:class:`rig.tcu.TcuRunner` (:func:`rig.excite.inprocess.lockstep_tcu`) and
:class:`rig.excite.Exciter` and compared tick by tick.

1. calibration on healthy training runs: every suite family and validation preset at
   each ``--temps`` oil temperature (``--envelope validation``: the five validation
   presets at 40 C only, the envelope the shipped model was validated in);
2. false alarms over ``--healthy-hours`` of other healthy runs (other seeds);
3. every fault kind at ``--scales`` of its significant magnitude on each validation
   preset, onset at ``--onset`` s: detected within 0.5 s, delay, isolated class;
4. the observer's per-frame cost with and without the bus monitor and detector, side by
   side over the same frames (best of ``--rounds``).

Writes ``report.md``, ``report.json``, the calibration ``diagnosis.npz`` (for the ``--models``:
copy it into that directory and ``rig observe`` diagnoses with it) and PNG figures to ``--out``.

    .venv/bin/python benchmarks/diagnosis.py --healthy-hours 5
    .venv/bin/python benchmarks/diagnosis.py --envelope validation --healthy-hours 1
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import can
from tqdm import tqdm

import rig
from rig.codec import Codec
from rig.diagnosis.evaluate import calibrate_frames, diagnose_frames
from rig.diagnosis.report import DiagnosisReport, plot_trace, score
from rig.diagnosis.traffic import lockstep_frames
from rig.excite import Exciter
from rig.excite.inprocess import lockstep_tcu
from rig.faults import KINDS, FaultSpec
from rig.observer.models import CALIBRATION_FILE, load_observer
from rig.observer.offline import observe_frames
from rig.plant import Plant
from rig.profiles import build_profile
from rig.suite.families import FAMILIES
from rig.vocab import PRESSURE, STEP_S, TICK_SIGNALS, Clock

VALIDATION = ("mpc-slow", "mpc-step", "apc-slow", "apc-step", "combined")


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
                if name in FAMILIES:
                    profile = FAMILIES[name].profile(duration, run_seed=seed0 + i)
                else:
                    profile = build_profile(name, seed=seed0 + i)
                yield f"{name}@{temp:g}C#{i}", profile, temp
        i += 1


def bus_sample(model_codec: Codec, duration: float, seed: int) -> float:
    """Largest |P_Eff| difference by tick between the virtual-bus run and the in-process one."""
    profile = build_profile("apc-step", duration=duration)
    pressure_id, tick = model_codec.frame_id(PRESSURE), TICK_SIGNALS[PRESSURE]
    with (
        lockstep_tcu(Plant(seed=seed), "faults-bench") as (channel, _),
        can.Bus(interface="virtual", channel=channel) as host_bus,
        can.Bus(interface="virtual", channel=channel) as log_bus,
    ):
        Exciter(host_bus).run(profile, clock=Clock.LOCKSTEP, progress=False)
        bus_p: dict[int, float] = {}
        while (msg := log_bus.recv(0.0)) is not None:
            if msg.arbitration_id == pressure_id:
                s = model_codec.decode(msg).signals
                bus_p[int(s[tick])] = float(s["P_Eff"])
    frames, _ = lockstep_frames(profile, seed=seed, codec=model_codec)
    local = {}
    for msg in frames:
        if msg.arbitration_id == pressure_id:
            s = model_codec.decode(msg).signals
            local[int(s[tick])] = float(s["P_Eff"])
    if set(bus_p) != set(local):
        raise SystemExit(f"bus sample: {len(bus_p)} ticks over the bus, {len(local)} in-process")
    return max(abs(bus_p[k] - local[k]) for k in local)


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
    parser.add_argument("--envelope", choices=("full", "validation"), default="full")
    parser.add_argument("--temps", default="20,40,60,90", help="oil temperatures (C)")
    parser.add_argument("--train-s", type=float, default=60.0, help="s per training family run")
    parser.add_argument("--healthy-hours", type=float, default=5.0)
    parser.add_argument("--healthy-s", type=float, default=120.0, help="s per healthy family run")
    parser.add_argument("--scales", default="0.5,1,2,4", help="of the significant magnitude")
    parser.add_argument("--onset", type=float, default=8.0, help="fault onset (s)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--bus-sample-s", type=float, default=10.0)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out/diagnosis"))
    args = parser.parse_args(argv)
    temps = [float(t) for t in args.temps.split(",")]
    scales = [float(s) for s in args.scales.split(",")]
    args.out.mkdir(parents=True, exist_ok=True)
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
    n_train = len(names) * (1 if args.envelope == "validation" else len(temps))
    training = []
    for name, profile, temp in tqdm(
        itertools.islice(healthy_experiments(args.envelope, temps, args.train_s, 0), n_train),
        total=n_train,
        desc="training",
        disable=quiet,
    ):
        training.append((name, lockstep_frames(profile, oil_temp_c=temp, seed=len(training))[0]))
    calibration = calibrate_frames(training, model, codec, model_sha256=loaded.fingerprint)
    calibration.save(args.out / CALIBRATION_FILE)
    print(
        f"calibration: h1 {calibration.h1:.3g}, h2 {calibration.h2:.3g} over "
        f"{calibration.training_hours:.2f} h",
        file=sys.stderr,
    )

    report = DiagnosisReport()
    healthy_steps = 0
    target = args.healthy_hours * 3600.0 / STEP_S
    bar = tqdm(total=round(args.healthy_hours * 3600), desc="healthy s", disable=quiet)
    plotted = False
    for name, profile, temp in healthy_experiments(args.envelope, temps, args.healthy_s, 500):
        if healthy_steps >= target:
            break
        frames, _ = lockstep_frames(profile, oil_temp_c=temp, seed=10_000 + healthy_steps)
        diagnosis = diagnose_frames(frames, model, calibration, codec, name)
        report.false_alarms += len(diagnosis.alarms)
        healthy_steps += len(profile.t)
        bar.update(round(len(profile.t) * STEP_S))
        if diagnosis.alarms and not plotted:
            plot_trace(diagnosis, args.out / "false_alarm.png", f"false alarm: {name}", None)
            plotted = True
    bar.close()
    report.healthy_hours = healthy_steps * STEP_S / 3600.0

    trials = [(k, m, p) for k in KINDS for m in magnitudes(k, scales) for p in VALIDATION]
    for kind, magnitude, preset in tqdm(trials, desc="faults", disable=quiet):
        profile = build_profile(preset)
        spec = FaultSpec(kind.name, onset=args.onset, magnitude=magnitude)
        frames, records = lockstep_frames(profile, [spec], seed=hash((kind.code, preset)) % 1000)
        diagnosis = diagnose_frames(frames, model, calibration, codec, preset)
        report.trials.append(score(diagnosis, records[0], preset))
        if preset == "combined" and magnitude == kind.significant:
            plot_trace(
                diagnosis,
                args.out / f"fault_{kind.name}.png",
                f"{kind.name} {magnitude:g} {kind.unit} on {preset}",
                records[0]["onset_tick"],
            )

    sample, _ = lockstep_frames(build_profile("combined"), seed=3)
    costs = cost(sample, model, calibration, codec, args.rounds)
    text = (
        f"# Diagnosis benchmark ({args.envelope} envelope)\n\n"
        f"Bus sample: max |dP_Eff| {deviation:.4f} bar between the virtual bus and in-process "
        f"traffic over {args.bus_sample_s:g} s.\n\n"
        f"Calibration: {calibration.training_hours:.2f} h of healthy training traffic, "
        f"h1 {calibration.h1:.3g}, h2 {calibration.h2:.3g}.\n\n"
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
                "cost": costs,
                "bus_sample_max_dp_bar": deviation,
                "envelope": args.envelope,
                "argv": sys.argv[1:],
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
