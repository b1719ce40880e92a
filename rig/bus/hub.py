"""The loopback hub server: a cross-process CAN bus on 127.0.0.1 for machines without SocketCAN.

Every client is a TCP connection carrying :mod:`rig.bus.protocol` records; it joins
the bus with its hello record, which the hub acknowledges. The hub stamps each
frame with its arrival time and relays it, in order, to every *other* client, like
a real bus (and back to its sender only when that client asked for
``receive_own_messages``). Started by ``rig bus up`` (in the background) or
``rig bus serve`` (in the foreground).

What the hub bounds, so that no client can exhaust it or starve the others:

- a connection that has not joined within ``hello_timeout`` seconds is dropped;
- frames from a connection that has not joined are dropped (and counted);
- a client whose send queue exceeds ``max_queue_frames`` is disconnected with a
  logged error, never silently starved, so it notices the loss; a connection that
  has not joined may have at most :data:`MAX_UNJOINED_REPLY_BYTES` of replies unread;
- each client's records are taken at most ``max_rate`` per second (bursts of
  ``burst`` records); beyond that the hub stops reading from it, so its own socket
  pushes back, and the records of the other clients are relayed in between;
- relayed records are valid classic CAN frames: DLC 0..8, known flag bits only,
  standard ids <= 0x7FF, extended ids <= 0x1FFFFFFF. Others are counted by reason
  in the statistics and dropped.

- at most ``max_unjoined`` connections may wait unjoined (by default a quarter of the
  hub's descriptor limit); a new one beyond that drops the oldest, so idle connections
  cannot use up the hub's descriptors and keep clients out;
- errors of the event loop (a failed ``accept``) are logged at most
  :data:`LOOP_ERRORS_PER_MINUTE` times a minute, with the count of those left out.

With a ``token`` (``rig bus up`` always sets one and keeps it in the bus record), a client
joins only after a challenge and response in which the hub proves first that it holds the
token, then the client (:data:`~rig.bus.protocol.CTRL_NONCE`); the token itself is never sent.

Timestamps come from a monotonic clock anchored once to the wall clock at start,
so a wall-clock step neither squeezes nor stretches the spacing of frames.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import os
import resource
import secrets
import signal
import socket
import struct
import time
from collections.abc import Callable
from typing import Any

from rig.bus.protocol import (
    CLIENT_PROVES,
    CTRL_HELLO,
    CTRL_NONCE,
    CTRL_PROOF,
    CTRL_REFUSED,
    CTRL_STATS,
    FLAG_CONTROL,
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_OWN,
    FLAG_REMOTE,
    HUB_PROVES,
    NONCE_SIZE,
    OFFSET_FLAGS,
    PROOF_SIZE,
    RECORD,
    RECORD_SIZE,
    REFUSED_TOKEN,
    TOKEN_SIZE,
    control_record,
    is_loopback,
    proof,
    proof_records,
)

log = logging.getLogger("rig.bus.hub")

_U64 = struct.Struct("<Q")
_TIMESTAMP = struct.Struct("<d")
#: ``(arbitration id, flags, dlc)`` of a record.
_HEAD = struct.Struct("<8xIBB")

#: Default bound of each client's send queue: 20 s of a saturated 1 Mbit/s bus.
DEFAULT_MAX_QUEUE_FRAMES = 160_000
#: Seconds a connection may stay without joining (statistics queries are answered at once).
DEFAULT_HELLO_TIMEOUT_S = 5.0
#: Default bound of the records taken from one client per second: a saturated 1 Mbit/s bus
#: of the shortest frames, and 4x what lockstep at 40x real time sends.
DEFAULT_MAX_RATE = 20_000.0
#: Default number of records taken from one client before the other clients' turn.
DEFAULT_BURST = 256
#: Replies a connection that has not joined may leave unread before it is dropped.
MAX_UNJOINED_REPLY_BYTES = 64 * 1024
#: Event-loop errors (failed accepts ...) logged a minute at most; the others are counted.
LOOP_ERRORS_PER_MINUTE = 10


def default_max_unjoined() -> int:
    """A quarter of this process's descriptor limit: unjoined connections never exhaust it."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    return max(4, (soft if soft != resource.RLIM_INFINITY else 4096) // 4)


_CLIENT_FLAGS = FLAG_EXTENDED | FLAG_REMOTE | FLAG_ERROR


def _id_limit(flags: int) -> int:
    """The largest arbitration id a frame with ``flags`` may carry, or -1 if none is valid."""
    if flags & ~_CLIENT_FLAGS:
        return -1
    return 0x1FFFFFFF if flags & (FLAG_EXTENDED | FLAG_ERROR) else 0x7FF


#: Indexed by the flags byte: the id bound of a valid frame (control records: -1, handled apart).
_ID_LIMIT = tuple(_id_limit(flags) for flags in range(256))


class Hub:
    """The relay state shared by all client connections.

    ``clock`` (monotonic seconds) spaces the timestamps; ``wall_clock`` is read once
    to anchor them to the epoch.
    """

    def __init__(
        self,
        max_queue_frames: int = DEFAULT_MAX_QUEUE_FRAMES,
        *,
        hello_timeout: float = DEFAULT_HELLO_TIMEOUT_S,
        max_rate: float = DEFAULT_MAX_RATE,
        burst: int = DEFAULT_BURST,
        token: bytes | None = None,
        max_unjoined: int | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        loop: asyncio.AbstractEventLoop | None = None,
    ) -> None:
        if token is not None and len(token) != TOKEN_SIZE:
            raise ValueError(f"the hub token has {TOKEN_SIZE} bytes, not {len(token)}")
        self.max_queue_bytes = max_queue_frames * RECORD_SIZE
        self.hello_timeout = hello_timeout
        self.max_rate = max_rate
        self.burst = burst
        self.token = token
        self.max_unjoined = default_max_unjoined() if max_unjoined is None else max_unjoined
        self.clock = clock
        self.loop = loop
        #: Clients on the bus: connections that sent their hello (a statistics query never does).
        self.clients: list[_Client] = []
        #: Connections not (yet) joined, oldest first (a dict keeps insertion order).
        self.unjoined: dict[_Client, None] = {}
        self.started = wall_clock()
        self._epoch = self.started - clock()
        self.frames_relayed = 0
        self.rejected = {"dlc": 0, "id": 0, "flags": 0, "control": 0, "not_joined": 0}
        self.partial_records = 0
        self.connections_total = 0
        self.slow_disconnects = 0
        self.hello_timeouts = 0
        self.request_floods = 0
        self.auth_failures = 0
        self.throttled = 0
        self.unjoined_evictions = 0
        self.loop_errors = 0
        self._last_timestamp = 0.0

    def stats(self) -> dict[str, object]:
        return {
            "pid": os.getpid(),
            "started": self.started,
            "clients": len(self.clients),
            "connections_total": self.connections_total,
            "frames_relayed": self.frames_relayed,
            "malformed_records": sum(self.rejected.values()) + self.partial_records,
            "rejected_records": dict(self.rejected),
            "partial_records": self.partial_records,
            "slow_client_disconnects": self.slow_disconnects,
            "hello_timeouts": self.hello_timeouts,
            "request_floods": self.request_floods,
            "auth_failures": self.auth_failures,
            "throttled": self.throttled,
            "unjoined_evictions": self.unjoined_evictions,
            "loop_errors": self.loop_errors,
            "authenticated": self.token is not None,
        }

    def now(self) -> float:
        """Seconds since the epoch, from the monotonic clock and the anchor taken at start."""
        return self._epoch + self.clock()

    def relay(self, sender: _Client, chunk: bytearray) -> None:
        """Stamp the valid frames among the whole records in ``chunk``, relay them to the others."""
        if not sender.joined:
            self._relay_unjoined(sender, chunk)
            return
        now = self._epoch + self.clock()
        last = self._last_timestamp
        pack_into = _TIMESTAMP.pack_into
        head = _HEAD.unpack_from
        limits = _ID_LIMIT
        bad: list[int] | None = None
        for offset in range(0, len(chunk), RECORD_SIZE):
            arbitration_id, flags, dlc = head(chunk, offset)
            if dlc > 8 or arbitration_id > limits[flags]:
                if bad is None:
                    bad = []
                bad.append(offset)
                continue
            # Strictly increasing arrival times keep logs sortable without reordering.
            last = now if now > last + 1e-6 else last + 1e-6
            pack_into(chunk, offset, last)
        self._last_timestamp = last
        if bad is not None:
            chunk = self._take_out(sender, chunk, bad)
            if not chunk:
                return
        # ``chunk`` is never changed after this: the transports may keep it unsent.
        self.frames_relayed += len(chunk) // RECORD_SIZE
        for client in self.clients:
            if client is not sender:
                client.deliver(chunk)
            elif sender.receive_own:
                own = bytearray(chunk)
                for offset in range(OFFSET_FLAGS, len(own), RECORD_SIZE):
                    own[offset] |= FLAG_OWN
                client.deliver(own)

    def _take_out(self, sender: _Client, chunk: bytearray, bad: list[int]) -> bytearray:
        """``chunk`` without the records at ``bad``; control records among them are served."""
        frames = bytearray()
        start = 0
        for offset in bad:
            frames += chunk[start:offset]
            start = offset + RECORD_SIZE
            record = chunk[offset:start]
            if record[OFFSET_FLAGS] & FLAG_CONTROL:
                self._control(sender, record)
            else:
                self._reject(record)
        frames += chunk[start:]
        return frames

    def _reject(self, record: bytearray) -> None:
        _, flags, dlc = _HEAD.unpack_from(record)
        reason = "flags" if _ID_LIMIT[flags] < 0 else "dlc" if dlc > 8 else "id"
        self.rejected[reason] += 1

    def _relay_unjoined(self, sender: _Client, chunk: bytearray) -> None:
        """Records of a connection before its hello, one by one: control, or frames not relayed."""
        for offset in range(0, len(chunk), RECORD_SIZE):
            record = chunk[offset : offset + RECORD_SIZE]
            if sender.joined:
                self.relay(sender, chunk[offset:])
                return
            if record[OFFSET_FLAGS] & FLAG_CONTROL:
                self._control(sender, record)
            else:
                self.rejected["not_joined"] += 1
            if sender.closing:
                return

    def _control(self, client: _Client, record: bytearray) -> None:
        _, command, _, dlc, payload = RECORD.unpack(record)
        if command == CTRL_HELLO:
            if self.token is not None and not client.proved(self.token):
                self.auth_failures += 1
                log.warning("client %s refused: it did not prove it holds the token", client.peer)
                client.refuse(REFUSED_TOKEN)
                return
            client.join(bool(payload[0] & 1))
        elif command == CTRL_NONCE and self.token is not None and client.hub_nonce is None:
            client.client_nonce = bytes(payload[: min(dlc, NONCE_SIZE)])
            client.hub_nonce = secrets.token_bytes(NONCE_SIZE)
            client.deliver(
                control_record(CTRL_NONCE, client.hub_nonce)
                + proof_records(
                    proof(self.token, HUB_PROVES, client.client_nonce, client.hub_nonce)
                )
            )
        elif command == CTRL_PROOF and len(client.proof_presented) < PROOF_SIZE:
            client.proof_presented += payload[: min(dlc, 8)]
        elif command == CTRL_STATS:
            document = json.dumps(self.stats()).encode()
            client.deliver(
                RECORD.pack(self.now(), CTRL_STATS, FLAG_CONTROL, 0, _U64.pack(len(document)))
                + document
            )
        else:
            self.rejected["control"] += 1


class _Client(asyncio.Protocol):
    def __init__(self, hub: Hub) -> None:
        self.hub = hub
        self.receive_own = False
        self.joined = False
        self.closing = False
        self.peer = "?"
        #: The challenges of this connection (set by its :data:`CTRL_NONCE`) and its proof.
        self.client_nonce = b""
        self.hub_nonce: bytes | None = None
        self.proof_presented = bytearray()
        self.transport: asyncio.Transport
        self._buffer = bytearray()
        #: Records this client may still send now (refilled at ``max_rate`` up to ``burst``).
        self._tokens = float(hub.burst)
        self._refilled = hub.clock()
        #: Bytes its send queue may hold before it is dropped.
        self._queue_limit = MAX_UNJOINED_REPLY_BYTES
        self._paused = False
        self._scheduled = False
        self._hello_timer: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        sock = transport.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        peer = transport.get_extra_info("peername")
        self.peer = f"{peer[0]}:{peer[1]}" if peer else "?"
        hub = self.hub
        hub.connections_total += 1
        if len(hub.unjoined) >= hub.max_unjoined:
            hub.unjoined_evictions += 1
            next(iter(hub.unjoined)).abort()  # the oldest waiting: a new client gets its turn
        hub.unjoined[self] = None
        loop = self.hub.loop
        if loop is not None:
            self._hello_timer = loop.call_later(self.hub.hello_timeout, self._hello_expired)

    def proved(self, token: bytes) -> bool:
        """Whether this client answered the hub's challenge with the proof ``token`` gives."""
        if self.hub_nonce is None:
            return False
        expected = proof(token, CLIENT_PROVES, self.client_nonce, self.hub_nonce)
        return hmac.compare_digest(bytes(self.proof_presented), expected)

    def _hello_expired(self) -> None:
        if not self.joined and not self.closing:
            self.hub.hello_timeouts += 1
            log.info("client %s dropped: no hello within %g s", self.peer, self.hub.hello_timeout)
            self.abort()

    def join(self, receive_own: bool) -> None:
        self.receive_own = receive_own
        if not self.joined:
            self.joined = True
            self._queue_limit = self.hub.max_queue_bytes
            if self._hello_timer is not None:
                self._hello_timer.cancel()
            self.hub.clients.append(self)
            self.hub.unjoined.pop(self, None)
            log.info("client %s joined the bus (%d clients)", self.peer, len(self.hub.clients))
        self.deliver(control_record(CTRL_HELLO))

    def refuse(self, reason: int) -> None:
        self.transport.write(control_record(CTRL_REFUSED, bytes([reason])))
        self.closing = True
        self.transport.close()

    def data_received(self, data: bytes) -> None:
        records, partial = divmod(len(data), RECORD_SIZE)
        if not partial and not self._buffer and records <= self._tokens and not self._scheduled:
            # The usual case, taken without a copy through the buffer or a clock reading.
            self._tokens -= records
            self.hub.relay(self, bytearray(data))
            return
        self._buffer += data
        if not self._scheduled:
            self._drain()

    def _drain(self) -> None:
        """Relay the whole records buffered, within this client's rate and burst bounds."""
        self._scheduled = False
        if self.closing:
            return
        hub = self.hub
        buffer = self._buffer
        available = len(buffer) // RECORD_SIZE
        if available > self._tokens:
            now = hub.clock()
            self._tokens = min(
                float(hub.burst), self._tokens + (now - self._refilled) * hub.max_rate
            )
            self._refilled = now
        take = min(available, int(self._tokens))
        if take:
            self._tokens -= take
            size = take * RECORD_SIZE
            chunk = buffer[:size]
            del buffer[:size]
            hub.relay(self, chunk)
        if len(buffer) < RECORD_SIZE or self.closing:
            if self._paused and not self.closing:
                self._paused = False
                self.transport.resume_reading()
            return
        # More records wait: stop reading this client, give the others their turn, come back.
        if not self._paused:
            self._paused = True
            self.transport.pause_reading()
        loop = hub.loop
        assert loop is not None
        self._scheduled = True
        if self._tokens >= 1:
            loop.call_soon(self._drain)
        else:
            hub.throttled += 1
            loop.call_later((1.0 - self._tokens) / hub.max_rate, self._drain)

    def deliver(self, data: bytes | bytearray) -> None:
        """Queue ``data`` to this client; drop the client if its queue is over its bound."""
        transport = self.transport
        if transport.is_closing():
            return
        transport.write(data)
        if transport.get_write_buffer_size() > self._queue_limit:
            self._overflow()

    def _overflow(self) -> None:
        if self.joined:
            self.hub.slow_disconnects += 1
            log.error(
                "client %s cannot keep up (%d frames queued): disconnecting it",
                self.peer,
                self.transport.get_write_buffer_size() // RECORD_SIZE,
            )
        else:
            self.hub.request_floods += 1
            log.warning("client %s dropped: it does not read its replies", self.peer)
        self.abort()

    def abort(self) -> None:
        """Reset the connection: the client sees "connection reset", not a hub shutdown."""
        self.closing = True
        self.hub.unjoined.pop(self, None)
        sock = self.transport.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        self.transport.abort()

    def connection_lost(self, exc: Exception | None) -> None:
        if self._hello_timer is not None:
            self._hello_timer.cancel()
        if not self.closing:
            # What it sent before it closed is still relayed, in order.
            whole = len(self._buffer) - len(self._buffer) % RECORD_SIZE
            if whole:
                chunk = self._buffer[:whole]
                del self._buffer[:whole]
                self.hub.relay(self, chunk)
        self.closing = True
        self.hub.unjoined.pop(self, None)
        if self._buffer and len(self._buffer) % RECORD_SIZE:
            self.hub.partial_records += 1
        if self in self.hub.clients:
            self.hub.clients.remove(self)
            log.info(
                "client %s left%s (%d clients)",
                self.peer,
                f": {exc}" if exc else "",
                len(self.hub.clients),
            )


class _LoopErrorLog:
    """The event loop's exception handler: every error counted, at most
    :data:`LOOP_ERRORS_PER_MINUTE` logged a minute (one line each, no traceback), so a
    client provoking errors (exhausting descriptors) cannot flood the hub's log."""

    def __init__(self, hub: Hub) -> None:
        self.hub = hub
        self.window_start = -60.0
        self.logged = 0
        self.left_out = 0

    def __call__(self, loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        self.hub.loop_errors += 1
        now = self.hub.clock()
        if now - self.window_start >= 60.0:
            if self.left_out:
                log.error("%d more event-loop errors in the last minute, not logged", self.left_out)
            self.window_start, self.logged, self.left_out = now, 0, 0
        if self.logged >= LOOP_ERRORS_PER_MINUTE:
            self.left_out += 1
            return
        self.logged += 1
        exception = context.get("exception")
        log.error(
            "%s%s", context.get("message", "event-loop error"), f": {exception}" * bool(exception)
        )


async def serve(
    host: str = "127.0.0.1",
    port: int = 0,
    *,
    ready: Callable[[dict[str, object]], None] | None = None,
    stop: asyncio.Event | None = None,
    **options: Any,
) -> None:
    """Run a hub on ``host:port`` (loopback only) until ``stop`` is set (or SIGTERM/SIGINT).

    ``options`` are :class:`Hub`'s. ``ready`` is called with ``{host, port, pid}`` once
    listening (and ``token``, hex, if the hub has one).
    """
    if not is_loopback(host):
        raise ValueError(f"the hub binds loopback only, not {host!r}")
    loop = asyncio.get_running_loop()
    hub = Hub(loop=loop, **options)
    loop.set_exception_handler(_LoopErrorLog(hub))
    # asyncio accepts up to ``backlog`` connections at a time before the evicted ones are
    # closed: kept small, the descriptors in flight stay well under the limit.
    backlog = min(100, max(8, hub.max_unjoined // 4))
    server = await loop.create_server(
        lambda: _Client(hub), host, port, reuse_address=True, backlog=backlog
    )
    bound_host, bound_port = server.sockets[0].getsockname()[:2]
    log.info("loopback hub listening on %s:%d (pid %d)", bound_host, bound_port, os.getpid())
    if ready is not None:
        info: dict[str, object] = {"host": bound_host, "port": bound_port, "pid": os.getpid()}
        if hub.token is not None:
            info["token"] = hub.token.hex()
        ready(info)
    stop = stop or asyncio.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(signum, stop.set)
    async with server:
        await stop.wait()
        server.close()
        for client in list(hub.clients):
            client.transport.close()
    log.info("loopback hub stopped: %s", json.dumps(hub.stats()))
