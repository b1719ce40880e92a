"""Adversarial cases of ``rig observe`` that fail on 84d53dd. A SIGHUP while the daemon is
still loading its models (and compiling its kernels: 1-12 s here) kills it, because the
SIGHUP handler is installed only after :class:`ObserverDaemon` is built. The docs promise
that SIGHUP reloads the models and never ends the observer.

Reproduce by hand: ``rig bus up; rig observe --models models & sleep 1.5; kill -HUP $!``
(exit 129, nothing logged). And the report of a log of two runs still
plots the second run 655 s after the first (issue 16.10).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import rig
from rig import status

#: Runs ``rig observe`` with a SIGHUP delivered while the models load (as a reload request
#: sent right after a restart does), on a private python-can virtual bus.
OBSERVE_WITH_EARLY_SIGHUP = r"""
import os, signal, sys
import rig.observer
from rig.cli import main

real_load = rig.observer.load_observer

def load_during_a_sighup(path):
    os.kill(os.getpid(), signal.SIGHUP)
    return real_load(path)

rig.observer.load_observer = load_during_a_sighup
sys.exit(main(["observe", "--models", sys.argv[1], "-i", "virtual", "-c", "adversarial"]))
"""


def test_a_sighup_while_the_models_load_does_not_kill_the_observer(tmp_path: Path) -> None:
    status_file = tmp_path / "observe.status"
    process = subprocess.Popen(
        [sys.executable, "-c", OBSERVE_WITH_EARLY_SIGHUP, str(rig.MODELS_DIR)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, status.STATUS_FILE_ENV: str(status_file)},
    )
    try:
        deadline = time.monotonic() + 120
        while status.last_event(status_file, status.READY) is None:
            if process.poll() is not None or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, f"rig observe ended with {process.returncode}: {err[-500:]}"


def test_the_observer_report_does_not_place_a_second_run_650_s_later() -> None:
    """Issue 16.10: two ``rig excite`` runs in one log. ``rig export`` and ``rig identify`` now
    treat the TCU's tick restart as a new segment, but the observer report's time axis
    (``plant_time``) still unwraps the restart as a 16-bit wrap: ``rig observe --log two.log
    --report R`` plots the second run from 655 s, with an empty span in between."""
    from rig.codec import Codec
    from rig.observer.report import plant_time
    from rig.vocab import PRESSURE, tick_modulus

    run = np.arange(2250)
    t = plant_time(np.concatenate([run, run]), tick_modulus(Codec(), PRESSURE))
    assert np.max(np.diff(t)) < 60.0, f"the second run starts at {t[2250]:.1f} s"
