"""Adversarial command lines that fail on 84d53dd: a traceback instead of one line."""

from __future__ import annotations

import signal
import subprocess
import sys

MONITOR = (sys.executable, "-m", "rig", "monitor", "--plain", "-i", "virtual", "-c", "adversarial")


def test_a_tiny_monitor_rate_is_one_line_not_a_traceback() -> None:
    """``--rate`` accepts any positive number, but with 1e-300 redraws per second (and no
    ``--duration``) the wait is 1e300 s: ``threading.Event.wait`` raises OverflowError, a
    traceback and exit 1, at once."""
    process = subprocess.Popen(
        [*MONITOR, "--rate", "1e-300"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        _, err = process.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGTERM)  # still monitoring: it stops on SIGTERM
        _, err = process.communicate(timeout=60)
    assert "Traceback" not in err, err[-800:]
