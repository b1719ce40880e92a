"""Fixtures shared by the multi-process tests."""

from __future__ import annotations

import signal

import pytest


def pytest_configure(config):
    """Ctrl-C as on a terminal, even when pytest runs as a background job of a script.

    A non-interactive shell starts its background jobs with SIGINT ignored, and children
    inherit that through exec; the tests that press Ctrl-C on a rig process (SIGINT) would
    then see it ignored. A Python handler here is reset to the default in every child.
    """
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def isolated(tmp_path, monkeypatch):
    """No user bus configuration leaks in: a private rig state directory, no CAN_* variables."""
    monkeypatch.setenv("RIG_STATE_DIR", str(tmp_path / "state"))
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    return tmp_path
