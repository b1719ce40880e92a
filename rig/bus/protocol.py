"""Wire format of the loopback hub: fixed-size binary frame records.

Every record is :data:`RECORD_SIZE` bytes, little endian::

    f64 timestamp   set by the hub on arrival (seconds since the epoch)
    u32 arbitration id
    u8  flags        FLAG_* bits below
    u8  dlc          0..8
    2   padding
    8   data         padded with zeros

A record with :data:`FLAG_CONTROL` is not a CAN frame but a request between a
client and the hub; its arbitration id holds the ``CTRL_*`` command.
"""

from __future__ import annotations

import hashlib
import hmac
import struct

#: The python-can interface name of :class:`rig.bus.hub_client.HubBus`.
INTERFACE_NAME = "rig_hub"

RECORD = struct.Struct("<dIBB2x8s")
RECORD_SIZE = RECORD.size

FLAG_EXTENDED = 0x01
FLAG_REMOTE = 0x02
FLAG_ERROR = 0x04
#: Set by the hub on the copy of a frame it echoes back to its sender.
FLAG_OWN = 0x08
FLAG_CONTROL = 0x80

#: Client -> hub, first record of a connection; ``data[0]`` bit 0: echo own frames.
#: Hub -> client, the acknowledgement: the client is on the bus, and every frame
#: relayed from then on reaches it (the record precedes those frames in the stream).
CTRL_HELLO = 1
#: Client -> hub: request statistics. Hub -> client: ``data`` holds the length
#: (u64) of the JSON document that follows the record.
CTRL_STATS = 2

#: Client -> hub, before its hello when the hub has a token: ``data`` holds the client's
#: :data:`NONCE_SIZE`-byte challenge. Hub -> client, the answer: ``data`` holds the hub's own
#: challenge, and :data:`CTRL_PROOF` records follow with the hub's proof that it holds the
#: token. The client checks that proof *before* it proves anything itself, so the token is
#: never sent, and a process listening on a dead hub's port learns nothing from a client.
CTRL_NONCE = 3
#: Hub -> client, instead of the hello acknowledgement: ``data[0]`` holds the reason
#: (:data:`REFUSED_TOKEN`); the hub closes the connection after it.
CTRL_REFUSED = 4
REFUSED_TOKEN = 1
#: Either way, after the challenges: the next ``dlc`` bytes of a :data:`PROOF_SIZE`-byte proof
#: (:func:`proof`); the client sends its proof just before its hello.
CTRL_PROOF = 5
#: Bytes of the secret shared by an authenticated hub and its clients.
TOKEN_SIZE = 16
NONCE_SIZE = 8
PROOF_SIZE = hashlib.sha256().digest_size
#: Who proves: the proofs of hub and client differ, so neither can replay the other's.
HUB_PROVES = b"rig hub"
CLIENT_PROVES = b"rig client"

#: Byte offsets inside a record, for in-place edits by the hub.
OFFSET_FLAGS = 12
OFFSET_DLC = 13

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


def control_record(command: int, payload: bytes = b"") -> bytes:
    """A control record carrying up to 8 bytes of ``payload``."""
    return RECORD.pack(0.0, command, FLAG_CONTROL, len(payload), payload)


def proof(token: bytes, who: bytes, client_nonce: bytes, hub_nonce: bytes) -> bytes:
    """What ``who`` (:data:`HUB_PROVES` or :data:`CLIENT_PROVES`) sends to show it holds ``token``:
    HMAC-SHA256 of both challenges, so it is new on every connection and reveals nothing."""
    return hmac.new(token, who + client_nonce + hub_nonce, hashlib.sha256).digest()


def proof_records(data: bytes) -> bytes:
    """The :data:`CTRL_PROOF` records carrying ``data`` (8 bytes a record)."""
    return b"".join(control_record(CTRL_PROOF, data[i : i + 8]) for i in range(0, len(data), 8))


def parse_address(channel: str) -> tuple[str, int]:
    """``"127.0.0.1:PORT"`` (or ``"[::1]:PORT"``) -> ``(host, port)``."""
    host, sep, port_text = channel.rpartition(":")
    if not sep or not port_text.isdigit():
        raise ValueError(f"hub channel {channel!r} is not HOST:PORT (e.g. 127.0.0.1:29536)")
    port = int(port_text)
    if not 0 < port < 65536:
        raise ValueError(f"hub channel {channel!r}: port out of range")
    return host.strip("[]") or "127.0.0.1", port


def is_loopback(host: str) -> bool:
    return host in LOOPBACK_HOSTS or host.startswith("127.")
