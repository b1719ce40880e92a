"""The observer's per-step cost offline, before and after the compiled predictor, in one run.

*before* is the combined model's own predictor (:meth:`rig.ident.CombinedModel.predictor`,
numpy per network), *after* the compiled one the observer runs
(:func:`rig.observer.kernel.compiled_predictor`). Three levels, each timed over the same
simulated sequence with both predictors, interleaved over ``--rounds`` (best round kept):

- ``model``: push, one-step and free-run prediction of one step;
- ``observer``: :meth:`Observer.on_pressure` after its command (pairing, prefilter, model),
  without decoding;
- ``feed``: :meth:`Observer.feed` of the ``HIL_DutyCmd`` and ``TCU_Pressure`` frames of a
  step (E2E decode and checks included).

Before the timing both predictors run the sequence and their predictions are compared.

Then the diagnosis' cost, the compiled predictor throughout, in the same rounds: ``feed`` of
a step's two frames, and ``feed`` plus the answers encoded (``OBS_Pressure``; with the
detector ``OBS_Fault`` too) two ways: "full encode", each frame by ``Codec.encode`` of its
signals (the daemon before its ``OBS_Fault`` template), and "as published", by
:class:`rig.observer.Answers` as the daemon sends them now. Each without the detector, with
it calibrated on the sequence itself (healthy: no alarm), and with thresholds so low that an
alarm is in force at every step (the most a step can cost). The growth is against the
same level without the detector. The sequence's ``P_Line`` moves with the duties, so the
detector's line-pressure test runs on every step.

    .venv/bin/python benchmarks/observer_step.py
    .venv/bin/python benchmarks/observer_step.py --models models --steps 4000 --rounds 5
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

import rig
from rig.codec import Codec
from rig.diagnosis import Calibration, calibrate_frames
from rig.ident import CombinedModel
from rig.observer import Answers, Observer, load_observer_model, observe_frames
from rig.observer.core import StepPredictor
from rig.observer.kernel import compiled_predictor
from rig.vocab import COMMAND, OBS_FAULT, OBSERVED, PRESSURE, STATUS, STEP_S


def sequence(steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Duties, pressure and line pressure on the DBC's resolution; SOL held at 100 % over the
    middle third."""
    rng = np.random.default_rng(seed)
    k = np.arange(steps)
    pcsv = np.round(np.clip(20 + 8 * np.sin(k / 37) + rng.normal(0, 1, steps), 10, 30), 2)
    sol = np.round(np.clip(60 + 35 * np.sin(k / 23), 0, 100), 2)
    sol[steps // 3 : 2 * steps // 3] = 100.0
    y = np.round(3 + 2.5 * np.sin(k / 29) + rng.normal(0, 0.05, steps), 3)
    line = np.round(9.3 - 0.08 * pcsv - 0.3 * sol / 100 + rng.normal(0, 0.02, steps), 3)
    return pcsv, sol, y, line


def model_step(make: Callable[[], StepPredictor], pcsv, sol, y) -> tuple[float, np.ndarray]:
    predictor = make()
    out = np.empty((len(y), 2))
    push, predict, simulate = predictor.push, predictor.predict_next, predictor.simulate_next
    t = time.perf_counter()
    for k in range(len(y)):
        push((pcsv[k], sol[k]), y[k])
        out[k] = predict(), simulate()
    return (time.perf_counter() - t) / len(y), out


def observer_for(
    model: CombinedModel,
    make: Callable[[], StepPredictor],
    codec: Codec,
    calibration: Calibration | None = None,
) -> Observer:
    observer = Observer(model, codec, calibration=calibration)
    observer._predictor = make()  # the benchmark's one way to run the observer on either predictor
    return observer


def observer_step(model, make, codec, pcsv, sol, y) -> float:
    observer = observer_for(model, make, codec)
    observer.lockstep = True
    on_command, on_pressure = observer._on_command, observer.on_pressure
    t0 = 100.0
    t = time.perf_counter()
    for k in range(len(y)):
        on_command(k, pcsv[k], sol[k], t0 + k * STEP_S)
        on_pressure(k, y[k], t0 + k * STEP_S + 0.001)
    return (time.perf_counter() - t) / len(y)


def feed_step(model, make, codec, frames, calibration=None, answer=None) -> float:
    """Per step: :meth:`Observer.feed` of its frames and, with ``answer``, the answers encoded:
    ``"answers"`` as the daemon publishes them (:class:`rig.observer.Answers`), ``"full"``
    each with :meth:`Codec.encode` of its signals (how the daemon encoded ``OBS_Fault`` before
    its no-fault template)."""
    observer = observer_for(model, make, codec, calibration)
    feed, encode = observer.feed, codec.encode
    answers = Answers(codec)
    pressure, fault = answers.pressure, answers.fault
    diagnosing = calibration is not None
    t = time.perf_counter()
    if answer is None:
        for msg in frames:
            feed(msg)
    elif answer == "full":
        for msg in frames:
            estimate = feed(msg)
            if estimate is not None:
                encode(OBSERVED, estimate.signals())
                if diagnosing:
                    encode(OBS_FAULT, estimate.fault_signals())
    else:
        for msg in frames:
            estimate = feed(msg)
            if estimate is not None:
                pressure(estimate)
                if diagnosing:
                    fault(estimate)
    return (time.perf_counter() - t) / ((len(frames) - 1) / 2)


def frames_of(codec: Codec, pcsv, sol, y, line) -> list:
    out = [codec.encode(STATUS, {"Clock_Mode": 1})]
    for k in range(len(y)):
        tick = k % 65536
        out.append(
            codec.encode(COMMAND, {"PCSV_Duty": pcsv[k], "SOL_Duty": sol[k], "Cmd_Tick": tick})
        )
        out.append(codec.encode(PRESSURE, {"P_Eff": y[k], "P_Line": line[k], "Step_Tick": tick}))
    for i, msg in enumerate(out):
        msg.timestamp = i * STEP_S / 2
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", type=Path, default=rig.MODELS_DIR, metavar="DIR")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    model = load_observer_model(args.models)
    codec = Codec()
    pcsv, sol, y, line = sequence(args.steps)
    frames = frames_of(codec, pcsv, sol, y, line)

    def compiled() -> StepPredictor:
        predictor = compiled_predictor(model)
        if predictor is None:
            raise SystemExit(f"{args.models}: no compiled predictor for this model's families")
        return predictor

    variants = {"before": model.predictor, "after": compiled}
    compiled()  # compile (or load numba's cache) outside the timing
    _, reference = model_step(model.predictor, pcsv, sol, y)
    _, fast = model_step(compiled, pcsv, sol, y)
    difference = float(np.nanmax(np.abs(reference - fast)))
    print(
        f"model: {args.models} ({model.structure_name}); {args.steps} steps, best of {args.rounds}"
    )
    print(f"largest difference between the predictions: {difference:.3g} bar")
    best = {(level, v): float("inf") for level in ("model", "observer", "feed") for v in variants}
    for _ in range(args.rounds):
        for name, make in variants.items():
            cost, _ = model_step(make, pcsv, sol, y)
            best["model", name] = min(best["model", name], cost)
            cost = observer_step(model, make, codec, pcsv, sol, y)
            best["observer", name] = min(best["observer", name], cost)
            cost = feed_step(model, make, codec, frames)
            best["feed", name] = min(best["feed", name], cost)
    print("per step (us)            before    after   ratio")
    for level, label in (
        ("model", "model (push+pred+sim)"),
        ("observer", "observer, no decode"),
        ("feed", "observer feed, 2 frames"),
    ):
        before, after = best[level, "before"] * 1e6, best[level, "after"] * 1e6
        print(f"{label:<24} {before:7.1f}  {after:7.1f}  {before / after:5.1f}x")
    diagnosis_cost(model, compiled, codec, frames, args.rounds)
    return 0


def diagnosis_cost(model, compiled, codec: Codec, frames: list, rounds: int) -> None:
    """The per-step cost without and with the detector, interleaved over ``rounds``."""
    healthy = calibrate_frames([("sequence", frames)], model, codec)
    alarmed = dataclasses.replace(
        healthy, h1=1e-12, h2=1e-12, h3=1e-12, h1_bin=[], h2_bin=[], h3_bin=[]
    )
    print(f"line-pressure test: {'on' if healthy.line_test else 'off'}")
    for name, cal in (("healthy", healthy), ("alarm", alarmed)):
        run = observe_frames(frames, model, codec, name, cal)
        print(
            f"detector {name}: {len(run.alarms)} alarm(s), {int((run.fault_class > 0).sum())} "
            f"of {len(run.fault_class)} steps in alarm"
        )
    variants = {"none": None, "healthy": healthy, "alarm": alarmed}
    answers = (None, "full", "answers")
    best = {(answer, v): float("inf") for answer in answers for v in variants}
    for _ in range(rounds):
        for answer in answers:
            for name, cal in variants.items():
                cost = feed_step(model, compiled, codec, frames, cal, answer)
                best[answer, name] = min(best[answer, name], cost)
    print("per step (us), compiled    none  detector  growth  alarm in force  growth")
    for answer, label in zip(
        answers,
        ("observer feed, 2 frames", "+ answers, full encode", "+ answers, as published"),
        strict=True,
    ):
        none, quiet, alarm = (best[answer, v] * 1e6 for v in variants)
        print(
            f"{label:<24} {none:7.1f}  {quiet:8.1f}  {100 * (quiet / none - 1):+5.1f} %"
            f"  {alarm:14.1f}  {100 * (alarm / none - 1):+5.1f} %"
        )


if __name__ == "__main__":
    raise SystemExit(main())
