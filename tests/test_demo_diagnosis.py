"""The demo's diagnosis stage on its own: calibration into the models directory, the faulty
experiments with the live observer, and the table."""

from __future__ import annotations

import json
import shutil
import time

import pytest

import rig
from rig.bus.hub_process import HubProcess
from rig.diagnosis import experiment_frames
from rig.diagnosis.calfile import CALIBRATION_FILE
from rig.logio.sidecar import write_sidecar
from rig.logio.writers import open_writer
from rig.observer import load_observer
from rig.profiles import build_profile

pytestmark = pytest.mark.slow


def test_the_diagnosis_stage_calibrates_runs_four_faults_and_tabulates_them(tmp_path):
    from rig.demo.diagnosis import FAULTS, run_diagnosis_stage
    from rig.demo.report import diagnosis_section
    from rig.demo.result import DemoResult

    models = tmp_path / "models"
    models.mkdir()
    shutil.copy(rig.MODELS_DIR / "combined.npz", models / "combined.npz")
    healthy = []
    for seed in range(3):
        path = tmp_path / f"healthy{seed}.log"
        frames, _ = experiment_frames(build_profile("combined", duration=12.0), seed=seed)
        with open_writer(path) as writer:
            for msg in frames:
                writer.on_message_received(msg)
        write_sidecar(path, {})
        healthy.append(path)
    said: list[str] = []
    with HubProcess() as hub:
        started = time.perf_counter()
        stage = run_diagnosis_stage(
            models,
            healthy,
            tmp_path / "out" / "diagnosis",
            ["-i", "rig_hub", "-c", hub.channel],
            progress=False,
            say=said.append,
        )
        print(f"diagnosis stage: {time.perf_counter() - started:.1f} s")
    assert load_observer(models).calibration == stage.calibration
    assert stage.calibration_path == models / CALIBRATION_FILE
    assert stage.calibration.sources == [p.name for p in healthy]
    assert [row["kind"] for row in stage.rows] == [kind for kind, _ in FAULTS]
    assert [row["class"] for row in stage.rows] == ["sensor", "actuator", "actuator", "bus"]
    for row in stage.rows:
        if row["clock"] == "lockstep":
            assert row["live_equals_offline"]  # else the stage would have failed
        assert row["detected"] == (row["delay_s"] is not None)
    result = DemoResult(diagnosis=stage)
    lines = diagnosis_section(result, tmp_path / "out")
    table = "\n".join(lines)
    assert "## Diagnosis" in table and "| offset | 0.3 | sensor | lockstep |" in table
    saved = json.loads((tmp_path / "out" / "diagnosis.json").read_text())
    assert saved["experiments"] == json.loads(json.dumps(stage.rows))
    assert any("calibrated on 36 s of healthy traffic" in line for line in said)
