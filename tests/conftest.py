"""Fixtures shared by the multi-process tests."""

from __future__ import annotations

import pytest


@pytest.fixture
def isolated(tmp_path, monkeypatch):
    """No user bus configuration leaks in: a private rig state directory, no CAN_* variables."""
    monkeypatch.setenv("RIG_STATE_DIR", str(tmp_path / "state"))
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    return tmp_path
