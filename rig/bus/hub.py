"""The loopback hub: a cross-process CAN bus on 127.0.0.1 for machines without SocketCAN.

Every client is a TCP connection carrying :mod:`rig.bus.protocol` records; it
joins the bus with its hello record, which the hub acknowledges. The hub stamps each frame with its arrival time and relays it, in order, to every
*other* client, like a real bus (and back to its sender only when that client
asked for ``receive_own_messages``). A client whose send queue exceeds
``max_queue_frames`` is disconnected with a logged error, never silently
starved, so it notices the loss. Run it with ``python -m rig.bus.hub`` or
``rig bus up``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rig.bus.protocol import (
    CTRL_HELLO,
    CTRL_STATS,
    FLAG_CONTROL,
    FLAG_OWN,
    OFFSET_DLC,
    OFFSET_FLAGS,
    RECORD,
    RECORD_SIZE,
    control_record,
    is_loopback,
)

log = logging.getLogger("rig.bus.hub")

_TIMESTAMP = struct.Struct("<d")
_U64 = struct.Struct("<Q")

#: Default bound of each client's send queue: 20 s of a saturated 1 Mbit/s bus.
DEFAULT_MAX_QUEUE_FRAMES = 160_000


class Hub:
    """The relay state shared by all client connections."""

    def __init__(self, max_queue_frames: int = DEFAULT_MAX_QUEUE_FRAMES) -> None:
        self.max_queue_bytes = max_queue_frames * RECORD_SIZE
        #: Clients on the bus: connections that sent their hello (a statistics query never does).
        self.clients: list[_Client] = []
        self.started = time.time()
        self.frames_relayed = 0
        self.malformed = 0
        self.connections_total = 0
        self.slow_disconnects = 0
        self._last_timestamp = 0.0

    def stats(self) -> dict[str, object]:
        return {
            "pid": os.getpid(),
            "started": self.started,
            "clients": len(self.clients),
            "connections_total": self.connections_total,
            "frames_relayed": self.frames_relayed,
            "malformed_records": self.malformed,
            "slow_client_disconnects": self.slow_disconnects,
        }

    def relay(self, sender: _Client, chunk: bytearray) -> None:
        """Stamp the whole records in ``chunk`` and send them to the other clients."""
        now = time.time()
        timestamp = self._last_timestamp
        frames = bytearray()
        for offset in range(0, len(chunk), RECORD_SIZE):
            flags = chunk[offset + OFFSET_FLAGS]
            if flags & FLAG_CONTROL:
                self._control(sender, chunk[offset : offset + RECORD_SIZE])
                continue
            if chunk[offset + OFFSET_DLC] > 8:
                self.malformed += 1
                continue
            # Strictly increasing arrival times keep logs sortable without reordering.
            timestamp = max(now, timestamp + 1e-6)
            record = chunk[offset : offset + RECORD_SIZE]
            _TIMESTAMP.pack_into(record, 0, timestamp)
            frames += record
        self._last_timestamp = timestamp
        if not frames:
            return
        self.frames_relayed += len(frames) // RECORD_SIZE
        data = bytes(frames)
        for client in self.clients:
            if client is sender:
                if sender.receive_own:
                    own = bytearray(data)
                    for offset in range(OFFSET_FLAGS, len(own), RECORD_SIZE):
                        own[offset] |= FLAG_OWN
                    client.deliver(bytes(own))
            else:
                client.deliver(data)

    def _control(self, client: _Client, record: bytearray) -> None:
        _, command, _, _, payload = RECORD.unpack(record)
        if command == CTRL_HELLO:
            client.receive_own = bool(payload[0] & 1)
            if client not in self.clients:
                self.clients.append(client)
                log.info("client %s joined the bus (%d clients)", client.peer, len(self.clients))
            client.transport.write(control_record(CTRL_HELLO))
        elif command == CTRL_STATS:
            document = json.dumps(self.stats()).encode()
            client.transport.write(
                RECORD.pack(time.time(), CTRL_STATS, FLAG_CONTROL, 0, _U64.pack(len(document)))
                + document
            )
        else:
            self.malformed += 1


class _Client(asyncio.Protocol):
    def __init__(self, hub: Hub) -> None:
        self.hub = hub
        self.receive_own = False
        self.peer = "?"
        self.transport: asyncio.Transport
        self._buffer = bytearray()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        sock = transport.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.peer = "%s:%s" % transport.get_extra_info("peername")[:2]
        self.hub.connections_total += 1

    def data_received(self, data: bytes) -> None:
        buffer = self._buffer
        buffer += data
        whole = len(buffer) - len(buffer) % RECORD_SIZE
        if whole:
            chunk = buffer[:whole]
            del buffer[:whole]
            self.hub.relay(self, chunk)

    def deliver(self, data: bytes) -> None:
        if self.transport.is_closing():
            return
        self.transport.write(data)
        queued = self.transport.get_write_buffer_size()
        if queued > self.hub.max_queue_bytes:
            self.hub.slow_disconnects += 1
            log.error(
                "client %s cannot keep up (%d frames queued): disconnecting it",
                self.peer,
                queued // RECORD_SIZE,
            )
            sock = self.transport.get_extra_info("socket")
            if (
                sock is not None
            ):  # reset, not close: the client sees "connection reset", not a hub shutdown
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            self.transport.abort()

    def connection_lost(self, exc: Exception | None) -> None:
        if self._buffer:
            self.hub.malformed += 1
        if self in self.hub.clients:
            self.hub.clients.remove(self)
            log.info(
                "client %s left%s (%d clients)",
                self.peer,
                f": {exc}" if exc else "",
                len(self.hub.clients),
            )


async def serve(
    host: str = "127.0.0.1",
    port: int = 0,
    *,
    max_queue_frames: int = DEFAULT_MAX_QUEUE_FRAMES,
    ready_file: Path | None = None,
    stop: asyncio.Event | None = None,
) -> None:
    """Run a hub on ``host:port`` (loopback only) until ``stop`` is set."""
    if not is_loopback(host):
        raise ValueError(f"the hub binds loopback only, not {host!r}")
    hub = Hub(max_queue_frames)
    loop = asyncio.get_running_loop()
    server = await loop.create_server(lambda: _Client(hub), host, port, reuse_address=True)
    bound_host, bound_port = server.sockets[0].getsockname()[:2]
    log.info("loopback hub listening on %s:%d (pid %d)", bound_host, bound_port, os.getpid())
    if ready_file is not None:
        tmp = ready_file.with_suffix(".tmp")
        tmp.write_text(json.dumps({"host": bound_host, "port": bound_port, "pid": os.getpid()}))
        tmp.replace(ready_file)
    stop = stop or asyncio.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(signum, stop.set)
    async with server:
        await stop.wait()
        server.close()
        for client in list(hub.clients):
            client.transport.close()
    log.info("loopback hub stopped: %s", json.dumps(hub.stats()))


class HubProcess:
    """A hub in a child process, for tests and benchmarks: ``with HubProcess() as hub: hub.channel``.

    ``stop()`` ends it with SIGTERM, ``kill()`` with SIGKILL; leaving the
    ``with`` block always reaps it. Its log is kept in ``log_lines()``.
    """

    def __init__(
        self, port: int = 0, max_queue_frames: int = DEFAULT_MAX_QUEUE_FRAMES, timeout: float = 15.0
    ) -> None:
        self._dir = tempfile.TemporaryDirectory(prefix="rig-hub-")
        ready = Path(self._dir.name) / "ready"
        self._log = Path(self._dir.name) / "hub.log"
        with self._log.open("wb") as log_file:
            self.process = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "rig.bus.hub",
                    "--port",
                    str(port),
                    "--ready-file",
                    str(ready),
                    "--max-queue-frames",
                    str(max_queue_frames),
                ],
                stdin=subprocess.DEVNULL,
                stdout=log_file,
                stderr=log_file,
            )
        deadline = time.monotonic() + timeout
        while not ready.exists():
            if self.process.poll() is not None or time.monotonic() > deadline:
                self.kill()
                raise RuntimeError(f"hub did not start: {self.log_text()}")
            time.sleep(0.01)
        info = json.loads(ready.read_text())
        self.host, self.port, self.pid = info["host"], info["port"], info["pid"]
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m rig.bus.hub", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "--host", default="127.0.0.1", help="loopback address to bind (default 127.0.0.1)"
    )
    parser.add_argument("--port", type=int, default=0, help="TCP port (default: any free port)")
    parser.add_argument(
        "--ready-file", type=Path, help="write {host, port, pid} (or {error}) here once listening"
    )
    parser.add_argument(
        "--daemon", action="store_true", help="fork into the background (used by `rig bus up`)"
    )
    parser.add_argument(
        "--max-queue-frames",
        type=int,
        default=DEFAULT_MAX_QUEUE_FRAMES,
        help="disconnect a client with more frames than this waiting to be sent to it",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO,
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if args.daemon and os.fork() > 0:
        os._exit(0)
    error = None
    if not is_loopback(args.host):
        error, code = f"the hub binds loopback only, not {args.host!r}", 2
    else:
        try:
            asyncio.run(
                serve(
                    args.host,
                    args.port,
                    max_queue_frames=args.max_queue_frames,
                    ready_file=args.ready_file,
                )
            )
        except OSError as exc:
            error, code = f"cannot listen on {args.host}:{args.port}: {exc}", 3
    if error is None:
        return 0
    log.error("%s", error)
    if args.ready_file is not None:
        args.ready_file.write_text(json.dumps({"error": error}))
    return code


if __name__ == "__main__":
    raise SystemExit(main())
