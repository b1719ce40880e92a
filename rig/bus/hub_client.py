"""``HubBus``: the python-can interface (``rig_hub``) of the loopback hub.

Any python-can tool works against the hub, e.g.
``python -m can.logger -i rig_hub -c 127.0.0.1:PORT``; without a channel it
connects to the hub that ``rig bus up`` started. A hub started by ``rig bus up``
admits only clients that prove they hold its token: ``token`` (hex), else the token of
the bus record when the channel is the recorded hub's, so python-can users need
nothing more. The hub proves first that it holds the token too, and the token itself
is never sent: a process listening on the port of a hub that died is refused before
it learns anything. The constructor returns once the
hub has acknowledged the client's hello, so every frame sent on the bus after
that reaches it. A closed or reset connection
raises :class:`can.CanOperationError` on the next ``send`` and, once the frames
already received have been delivered, on ``recv``; so does a frame the hub would drop
(FD, DLC over 8, an id beyond its format's range). Every failure to open the bus is a
:class:`can.CanInitializationError` (:class:`HubInitializationError`).
"""

from __future__ import annotations

import hmac
import secrets
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can

from rig.bus.protocol import (
    CLIENT_PROVES,
    CTRL_HELLO,
    CTRL_NONCE,
    CTRL_PROOF,
    CTRL_REFUSED,
    FLAG_CONTROL,
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_OWN,
    FLAG_REMOTE,
    HUB_PROVES,
    INTERFACE_NAME,
    NONCE_SIZE,
    PROOF_SIZE,
    RECORD,
    RECORD_SIZE,
    control_record,
    parse_address,
    proof,
    proof_records,
)
from rig.bus.state import read_recorded_bus
from rig.errors import BusError

_POLLRDHUP = getattr(select, "POLLRDHUP", 0)
_RECV_BYTES = 256 * 1024
#: Longest wait at shutdown for the hub to take every frame sent (s).
SHUTDOWN_DRAIN_S = 1.0


class HubInitializationError(can.CanInitializationError, BusError):
    """The loopback hub bus cannot be opened: python-can's initialization error (what
    python-can users catch) and a :class:`~rig.errors.BusError` (one line in rig's CLI)."""


class HubBus(can.BusABC):
    """A client of the loopback hub (classic CAN frames, DLC 0..8).

    ``connect_timeout``: seconds to connect and to be acknowledged by the hub;
    either failure raises :class:`HubInitializationError` (a
    :class:`can.CanInitializationError`).
    """

    def __init__(
        self,
        channel: str | None = None,
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        host: str | None = None,
        port: int | None = None,
        connect_timeout: float = 5.0,
        token: str | None = None,
        **kwargs: Any,
    ) -> None:
        host, port = _resolve_address(channel, host, port)
        self.address = f"{host}:{port}"
        secret = _token_for(host, port, token)
        try:
            sock = socket.create_connection((host, port), timeout=connect_timeout)
        except OSError as exc:
            raise HubInitializationError(
                f"cannot connect to the loopback hub at {self.address}: {exc} "
                "(is it running? see `rig bus status`)"
            ) from None
        sock.settimeout(None)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock
        self._send_lock = threading.Lock()
        self._recv_lock = threading.Lock()
        self._rx: deque[can.Message] = deque()
        self._rx_buffer = bytearray()
        self._lost: str | None = None
        self._rx_poll = select.poll()
        self._rx_poll.register(sock, select.POLLIN | _POLLRDHUP)
        self._tx_poll = select.poll()
        self._tx_poll.register(sock, _POLLRDHUP)
        self.channel = self.address
        self.channel_info = f"loopback hub {self.address}"
        self._joined = False
        self._refused: int | None = None
        self._hub_nonce: bytes | None = None
        self._hub_proof = bytearray()
        try:
            self._join(receive_own_messages, connect_timeout, secret)
        except BaseException:
            sock.close()
            raise
        super().__init__(channel=self.address, can_filters=can_filters, **kwargs)

    def _join(self, receive_own_messages: bool, timeout: float, token: bytes) -> None:
        """Join the bus: with a token, challenge the hub and check its proof before proving
        ours; then send the hello and wait for the hub's acknowledgement, from which on no
        frame misses us."""
        deadline = time.monotonic() + timeout
        hello = control_record(CTRL_HELLO, bytes([1 if receive_own_messages else 0]))
        try:
            if token:
                client_nonce = secrets.token_bytes(NONCE_SIZE)
                self._sock.sendall(control_record(CTRL_NONCE, client_nonce))
                self._wait(
                    lambda: self._hub_nonce is not None and len(self._hub_proof) >= PROOF_SIZE,
                    deadline,
                    timeout,
                    token,
                )
                assert self._hub_nonce is not None
                expected = proof(token, HUB_PROVES, client_nonce, self._hub_nonce)
                if not hmac.compare_digest(bytes(self._hub_proof[:PROOF_SIZE]), expected):
                    raise HubInitializationError(
                        f"the loopback hub at {self.address} does not prove it holds our token, "
                        "so we refused to join: wrong token, or not the rig hub recorded (another "
                        "process may listen on the port of a hub that died; run `rig bus up`)"
                    )
                hello = (
                    proof_records(proof(token, CLIENT_PROVES, client_nonce, self._hub_nonce))
                    + hello
                )
            self._sock.sendall(hello)
            self._wait(lambda: self._joined, deadline, timeout, token)
        except OSError as exc:
            raise HubInitializationError(
                f"lost the loopback hub at {self.address} while joining: {exc}"
            ) from None

    def _wait(
        self, done: Callable[[], bool], deadline: float, timeout: float, token: bytes
    ) -> None:
        """Read the hub's replies until ``done()``, a refusal, end of file or ``deadline``."""
        while not done():
            if self._refused is not None:
                raise HubInitializationError(
                    f"the loopback hub at {self.address} refused to let us join: "
                    + ("wrong token" if token else "it requires a token")
                    + " (python-can users: use the channel recorded by `rig bus up`, "
                    "or pass its token)"
                )
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not self._rx_poll.poll(int(remaining * 1000) + 1):
                raise HubInitializationError(
                    f"the loopback hub at {self.address} did not acknowledge joining within "
                    f"{timeout:g} s (is it a rig hub of this version? restart it with "
                    "`rig bus down` and `rig bus up`)"
                )
            data = self._sock.recv(_RECV_BYTES)
            if not data and self._refused is None:
                raise HubInitializationError(
                    f"the loopback hub at {self.address} closed the connection before "
                    "acknowledging joining"
                )
            self._feed(data)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        rx = self._rx
        if rx:
            return rx.popleft(), False
        with self._recv_lock:
            if rx:
                return rx.popleft(), False
            if self._lost:
                raise can.CanOperationError(self._lost)
            wait_ms = None if timeout is None else max(0, int(timeout * 1000))
            while True:
                if not self._rx_poll.poll(wait_ms):
                    return None, False
                try:
                    data = self._sock.recv(_RECV_BYTES)
                except OSError as exc:
                    data = b""
                    self._lost = f"lost the loopback hub at {self.address}: {exc}"
                if not data:
                    self._lost = (
                        self._lost or f"the loopback hub at {self.address} closed the connection"
                    )
                    if rx:
                        return rx.popleft(), False
                    raise can.CanOperationError(self._lost)
                self._feed(data)
                if rx:
                    return rx.popleft(), False
                if wait_ms is not None:
                    # Only control records arrived; do not wait a full timeout again.
                    wait_ms = 0

    def _feed(self, data: bytes) -> None:
        buffer = self._rx_buffer
        buffer += data
        whole = len(buffer) - len(buffer) % RECORD_SIZE
        if not whole:
            return
        append = self._rx.append
        message = can.Message
        for timestamp, arbitration_id, flags, dlc, payload in RECORD.iter_unpack(
            bytes(buffer[:whole])
        ):
            if flags & FLAG_CONTROL:
                self._joined = self._joined or arbitration_id == CTRL_HELLO
                if arbitration_id == CTRL_REFUSED:
                    self._refused = payload[0]
                elif arbitration_id == CTRL_NONCE and self._hub_nonce is None:
                    self._hub_nonce = payload[: min(dlc, NONCE_SIZE)]
                elif arbitration_id == CTRL_PROOF and len(self._hub_proof) < PROOF_SIZE:
                    self._hub_proof += payload[: min(dlc, 8)]
                continue
            append(
                message(
                    timestamp=timestamp,
                    arbitration_id=arbitration_id,
                    is_extended_id=bool(flags & FLAG_EXTENDED),
                    is_remote_frame=bool(flags & FLAG_REMOTE),
                    is_error_frame=bool(flags & FLAG_ERROR),
                    is_rx=not flags & FLAG_OWN,
                    dlc=dlc,
                    data=payload[:dlc] if not flags & FLAG_REMOTE else None,
                    check=False,
                )
            )
        del buffer[:whole]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_fd or msg.dlc > 8 or len(msg.data) > 8:
            raise can.CanOperationError(
                "the loopback hub carries classic CAN frames only (DLC 0..8)"
            )
        limit = 0x1FFFFFFF if msg.is_extended_id or msg.is_error_frame else 0x7FF
        if not 0 <= msg.arbitration_id <= limit:
            raise can.CanOperationError(
                f"arbitration id 0x{msg.arbitration_id:X} is beyond the "
                f"{'extended' if msg.is_extended_id else 'standard'} range (0..0x{limit:X}); "
                "the loopback hub would drop it"
            )
        flags = (
            (FLAG_EXTENDED if msg.is_extended_id else 0)
            | (FLAG_REMOTE if msg.is_remote_frame else 0)
            | (FLAG_ERROR if msg.is_error_frame else 0)
        )
        record = RECORD.pack(0.0, msg.arbitration_id, flags, msg.dlc, bytes(msg.data))
        with self._send_lock:
            for _, events in self._tx_poll.poll(0):
                if events & (_POLLRDHUP | select.POLLHUP | select.POLLERR):
                    raise can.CanOperationError(
                        f"the loopback hub at {self.address} closed the connection"
                    )
            if timeout is not None and not select.select([], [self._sock], [], timeout)[1]:
                raise can.CanOperationError(f"send to the loopback hub timed out after {timeout} s")
            try:
                self._sock.sendall(record)
            except OSError as exc:
                raise can.CanOperationError(
                    f"lost the loopback hub at {self.address}: {exc}"
                ) from None

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        sock = self._sock
        try:
            # Half-close and read to the hub's end-of-file before closing: closing a socket with
            # unread incoming data resets the connection, and the reset discards the frames this
            # client sent last that the hub had not read yet.
            sock.shutdown(socket.SHUT_WR)
            deadline = time.monotonic() + SHUTDOWN_DRAIN_S
            while (left := deadline - time.monotonic()) > 0:
                sock.settimeout(left)
                if not sock.recv(_RECV_BYTES):
                    break
        except OSError:
            pass
        sock.close()


def _resolve_address(channel: str | None, host: str | None, port: int | None) -> tuple[str, int]:
    if channel:
        try:
            return parse_address(str(channel))
        except ValueError as exc:
            raise HubInitializationError(str(exc)) from None
    if port:
        return host or "127.0.0.1", int(port)
    try:
        recorded = read_recorded_bus()
        if recorded and recorded.get("interface") == INTERFACE_NAME:
            return parse_address(str(recorded["channel"]))
    except (BusError, ValueError) as exc:
        raise HubInitializationError(f"rig_hub without a channel: {exc}") from None
    raise HubInitializationError(
        "rig_hub needs a channel HOST:PORT (or run `rig bus up` to start and record a hub)"
    )


def _token_for(host: str, port: int, token: str | None) -> bytes:
    """The token to present: ``token`` (hex), else the recorded hub's if it is at ``host:port``."""
    if token is None:
        try:
            recorded = read_recorded_bus()
        except BusError:
            recorded = None  # an unsafe or broken state directory: present nothing from it
        if (
            recorded
            and recorded.get("interface") == INTERFACE_NAME
            and _same_address(str(recorded["channel"]), host, port)
        ):
            token = recorded.get("token")
    if not token:
        return b""
    try:
        return bytes.fromhex(str(token))
    except ValueError:
        raise HubInitializationError("rig_hub token is not hexadecimal") from None


def _same_address(channel: str, host: str, port: int) -> bool:
    try:
        recorded_host, recorded_port = parse_address(channel)
    except ValueError:
        return False
    local = {"localhost", "127.0.0.1"}
    same_host = recorded_host == host or {recorded_host, host} <= local
    return same_host and recorded_port == port
