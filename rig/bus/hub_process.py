"""A loopback hub in a child process, for tests and benchmarks (``rig bus up`` is for users)."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rig.bus.hub import DEFAULT_MAX_QUEUE_FRAMES


class HubProcess:
    """A hub in a child process: ``with HubProcess() as hub: hub.channel``.

    It runs ``rig bus serve`` with the options given (``None``: the hub's default);
    ``auth=True`` makes it require a token, then in ``token``. ``stop()`` ends it with
    SIGTERM, ``kill()`` with SIGKILL; leaving the ``with`` block always reaps it. Its
    log is kept in ``log_text()``.
    """

    def __init__(
        self,
        port: int = 0,
        max_queue_frames: int = DEFAULT_MAX_QUEUE_FRAMES,
        timeout: float = 15.0,
        *,
        hello_timeout: float | None = None,
        max_rate: float | None = None,
        burst: int | None = None,
        auth: bool = False,
    ) -> None:
        self._dir = tempfile.TemporaryDirectory(prefix="rig-hub-")
        ready = Path(self._dir.name) / "ready"
        self._log = Path(self._dir.name) / "hub.log"
        command = [
            sys.executable,
            "-m",
            "rig",
            "bus",
            "serve",
            "--port",
            str(port),
            "--ready-file",
            str(ready),
            "--max-queue-frames",
            str(max_queue_frames),
        ]
        for flag, value in (
            ("--hello-timeout", hello_timeout),
            ("--max-rate", max_rate),
            ("--burst", burst),
        ):
            if value is not None:
                command += [flag, str(value)]
        if auth:
            command.append("--auth")
        with self._log.open("wb") as log_file:
            self.process = subprocess.Popen(
                command, stdin=subprocess.DEVNULL, stdout=log_file, stderr=log_file
            )
        deadline = time.monotonic() + timeout
        while not ready.exists():
            if self.process.poll() is not None or time.monotonic() > deadline:
                self.kill()
                raise RuntimeError(f"hub did not start: {self.log_text()}")
            time.sleep(0.01)
        info = json.loads(ready.read_text())
        self.host, self.port, self.pid = info["host"], info["port"], info["pid"]
        self.token: str | None = info.get("token")
        self.channel = f"{self.host}:{self.port}"

    def log_text(self) -> str:
        return self._log.read_text(errors="replace")

    def stop(self) -> int:
        if self.process.poll() is None:
            self.process.terminate()
        return self.process.wait(10)

    def kill(self) -> int:
        if self.process.poll() is None:
            self.process.kill()
        return self.process.wait(10)

    def __enter__(self) -> HubProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.kill()
        self._dir.cleanup()
