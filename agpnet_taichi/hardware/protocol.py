"""The line protocol between the host and the prototype's motor firmware (version ``PROTOCOL_VERSION``).

One message is one ASCII line::

    <lead><seq>,<TYPE>[,<field>...]*<CRC>\\n

``lead`` says who sent it: ``$`` the host, ``#`` the firmware, so that an echo or a looped-back port is recognised
instead of misread. ``CRC`` is the CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) of the bytes between the lead
and the ``*``, as four upper-case hex digits. Numbers are canonical decimal integers (no sign on zero, no leading
zeros, no ``+``), so every message has exactly one spelling and ``decode(encode(m)) == m``. Velocities are in
per-mille of the motor's full speed (-1000 .. 1000). The full table is in ``docs/hardware.md``.

``decode`` is strict: a frame that is cut, too long, not ASCII, fails its checksum, has an unknown type, the wrong
number of fields or a field out of range raises ``ProtocolError`` (with a ``reason`` code that the firmware sends
back in a NAK), never a best guess.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from typing import ClassVar, Union

PROTOCOL_VERSION = 1
"""Bumped on any change to the framing, a message's fields or their meaning; both ends refuse another version."""
HOST_LEAD = "$"
FIRMWARE_LEAD = "#"
VELOCITY_SCALE = 1000
"""Wire units per full motor speed: a velocity of 1.0 (full speed forward) is sent as 1000."""
MAX_FRAME = 80
"""Longest frame in bytes, terminator included (the longest valid one, a heartbeat, is 46)."""
SEQ_MAX = 65535
NAK_REASONS = ("FRAME", "CRC", "TYPE", "RANGE", "ESTOP", "VERSION")
"""Why the firmware refused a frame: unreadable framing, bad checksum, unknown or wrong-direction type, a field
out of range, e-stop latched, another protocol version."""

_RANGES = {
    "seq": (0, SEQ_MAX),
    "version": (1, 999),
    "left": (-VELOCITY_SCALE, VELOCITY_SCALE),
    "right": (-VELOCITY_SCALE, VELOCITY_SCALE),
    "blade": (-VELOCITY_SCALE, VELOCITY_SCALE),
    "uptime_ms": (0, 2**32 - 1),
    "watchdog_ms": (1, 60_000),
    "heartbeat_ms": (1, 60_000),
}
"""Accepted range of every integer field, by field name: one place for the encoder, the decoder and the docs."""
_INT = re.compile(r"0|-?[1-9][0-9]*")
_CRC = re.compile(r"[0-9A-F]{4}")
_TYPE = re.compile(r"[A-Z]+")


class ProtocolError(ValueError):
    """A frame or a message that breaks the protocol. ``reason`` is one of ``NAK_REASONS``; ``seq`` is the
    frame's sequence number when its checksum held and it could be read, else None."""

    def __init__(self, message: str, reason: str = "FRAME", seq: int | None = None):
        super().__init__(message)
        self.reason = reason
        self.seq = seq


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor (``crc16(b"123456789")`` is
    0x29B1). Bitwise, so the firmware can carry the same ten lines."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


@dataclass(frozen=True)
class _Message:
    """Base of every message: ``seq`` first, then the type's fields in wire order (their declaration order)."""

    TYPE: ClassVar[str]
    LEAD: ClassVar[str]
    seq: int

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "estop":
                if not isinstance(value, bool):
                    raise ProtocolError(f"{self.TYPE}.estop must be a bool, got {value!r}", "RANGE")
            elif f.name == "reason":
                if value not in NAK_REASONS:
                    raise ProtocolError(f"{self.TYPE}.reason must be one of {NAK_REASONS}, got {value!r}", "RANGE")
            else:
                lo, hi = _RANGES[f.name]
                if not (isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi):
                    raise ProtocolError(f"{self.TYPE}.{f.name} must be an integer in [{lo}, {hi}], got {value!r}",
                                        "RANGE")


# ---- host -> firmware ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Hello(_Message):
    """Opens the link: the host's protocol version. Answered by ``HelloReply`` (or NAK VERSION)."""

    TYPE: ClassVar[str] = "HELLO"
    LEAD: ClassVar[str] = HOST_LEAD
    version: int = PROTOCOL_VERSION


@dataclass(frozen=True)
class SetVelocity(_Message):
    """Set the three motors' velocities (per-mille of full speed); feeds the firmware's watchdog."""

    TYPE: ClassVar[str] = "VEL"
    LEAD: ClassVar[str] = HOST_LEAD
    left: int = 0
    right: int = 0
    blade: int = 0


@dataclass(frozen=True)
class Stop(_Message):
    """All motors to zero (not latched: the next ``SetVelocity`` moves them again)."""

    TYPE: ClassVar[str] = "STOP"
    LEAD: ClassVar[str] = HOST_LEAD


@dataclass(frozen=True)
class EStop(_Message):
    """All motors to zero and latch: every ``SetVelocity`` is refused (NAK ESTOP) until ``ResetEStop``."""

    TYPE: ClassVar[str] = "ESTOP"
    LEAD: ClassVar[str] = HOST_LEAD


@dataclass(frozen=True)
class ResetEStop(_Message):
    """Clear the e-stop latch; the motors stay at zero."""

    TYPE: ClassVar[str] = "RESET"
    LEAD: ClassVar[str] = HOST_LEAD


# ---- firmware -> host ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HelloReply(_Message):
    """Answers ``Hello`` (same seq): the firmware's protocol version, its watchdog timeout and heartbeat period."""

    TYPE: ClassVar[str] = "HELLO"
    LEAD: ClassVar[str] = FIRMWARE_LEAD
    version: int = PROTOCOL_VERSION
    watchdog_ms: int = 500
    heartbeat_ms: int = 100


@dataclass(frozen=True)
class Ack(_Message):
    """Accepts the host frame of the same seq; the motor velocities now applied (after any firmware limit)."""

    TYPE: ClassVar[str] = "ACK"
    LEAD: ClassVar[str] = FIRMWARE_LEAD
    left: int = 0
    right: int = 0
    blade: int = 0


@dataclass(frozen=True)
class Nak(_Message):
    """Refuses the host frame of the same seq (seq 0: the frame was unreadable), with one of ``NAK_REASONS``."""

    TYPE: ClassVar[str] = "NAK"
    LEAD: ClassVar[str] = FIRMWARE_LEAD
    reason: str = "FRAME"


@dataclass(frozen=True)
class Heartbeat(_Message):
    """Sent every ``heartbeat_ms`` by the firmware (seq: its own counter): uptime, motor state, e-stop latch."""

    TYPE: ClassVar[str] = "HB"
    LEAD: ClassVar[str] = FIRMWARE_LEAD
    uptime_ms: int = 0
    left: int = 0
    right: int = 0
    blade: int = 0
    estop: bool = False


HostMessage = Union[Hello, SetVelocity, Stop, EStop, ResetEStop]
FirmwareMessage = Union[HelloReply, Ack, Nak, Heartbeat]
Message = Union[HostMessage, FirmwareMessage]
HOST_MESSAGES = (Hello, SetVelocity, Stop, EStop, ResetEStop)
FIRMWARE_MESSAGES = (HelloReply, Ack, Nak, Heartbeat)
_BY_WIRE = {(cls.LEAD, cls.TYPE): cls for cls in HOST_MESSAGES + FIRMWARE_MESSAGES}
_SENDERS = {"host": HOST_LEAD, "firmware": FIRMWARE_LEAD}


def encode(msg: Message) -> bytes:
    """The frame of ``msg``, terminator included. The message checked its fields when it was built."""
    if not isinstance(msg, HOST_MESSAGES + FIRMWARE_MESSAGES):
        raise ProtocolError(f"msg must be a protocol message, got {type(msg).__name__}", "TYPE")
    fields = [str(msg.seq), msg.TYPE]
    for f in dataclasses.fields(msg)[1:]:
        value = getattr(msg, f.name)
        fields.append(str(int(value)) if isinstance(value, bool) else str(value))
    payload = ",".join(fields).encode("ascii")
    return b"%s%s*%04X\n" % (msg.LEAD.encode("ascii"), payload, crc16(payload))


def decode(line: bytes, sender: str | None = None) -> Message:
    """The message of one frame (terminator included; a ``\\r`` before the ``\\n`` is allowed, for serial
    monitors). ``sender`` ("host" or "firmware") refuses frames from the other side. Raises ``ProtocolError``."""
    if sender is not None and sender not in _SENDERS:
        raise ValueError(f"sender must be one of {tuple(_SENDERS)} or None, got {sender!r}")
    if not isinstance(line, (bytes, bytearray)):
        raise ProtocolError(f"a frame must be bytes, got {type(line).__name__}")
    line = bytes(line)
    if len(line) > MAX_FRAME:
        raise ProtocolError(f"frame of {len(line)} bytes is longer than the {MAX_FRAME} allowed")
    if not line.endswith(b"\n"):
        raise ProtocolError(f"truncated frame (no terminating newline): {line!r}")
    body = line[:-1][:-1] if line.endswith(b"\r\n") else line[:-1]
    if not body or any(c < 0x20 or c > 0x7E for c in body):
        raise ProtocolError(f"a frame must be printable ASCII and not empty: {line!r}")
    text = body.decode("ascii")
    lead = text[0]
    if lead not in (HOST_LEAD, FIRMWARE_LEAD):
        raise ProtocolError(f"a frame starts with {HOST_LEAD!r} or {FIRMWARE_LEAD!r}, got {text[:1]!r}: {line!r}")
    payload, star, crc_text = text[1:].rpartition("*")
    if not star or not _CRC.fullmatch(crc_text):
        raise ProtocolError(f"no '*' and four upper-case hex digits of checksum at the end: {line!r}")
    crc = crc16(payload.encode("ascii"))
    if crc != int(crc_text, 16):
        raise ProtocolError(f"bad checksum: frame says {crc_text}, payload gives {crc:04X}: {line!r}", "CRC")
    parts = payload.split(",")
    if len(parts) < 2 or not _TYPE.fullmatch(parts[1]):
        raise ProtocolError(f"a frame's payload is '<seq>,<TYPE>[,<field>...]': {line!r}")
    seq = _parse_int(parts[0], "seq", line, None)
    cls = _BY_WIRE.get((lead, parts[1]))
    if cls is None:
        raise ProtocolError(f"unknown message type {lead}{parts[1]}: {line!r}", "TYPE", seq)
    if sender is not None and lead != _SENDERS[sender]:
        raise ProtocolError(f"a {'host' if lead == HOST_LEAD else 'firmware'} frame where a {sender} frame was "
                            f"expected (an echo, or a looped-back port?): {line!r}", "TYPE", seq)
    fields = dataclasses.fields(cls)[1:]
    if len(parts) - 2 != len(fields):
        raise ProtocolError(f"{cls.TYPE} takes {len(fields)} field(s) after seq and type "
                            f"({', '.join(f.name for f in fields) or 'none'}), got {len(parts) - 2}: {line!r}",
                            "FRAME", seq)
    values = {}
    for f, text_value in zip(fields, parts[2:]):
        if f.name == "reason":
            values[f.name] = text_value
        elif f.name == "estop":
            if text_value not in ("0", "1"):
                raise ProtocolError(f"{cls.TYPE}.estop must be 0 or 1, got {text_value!r}: {line!r}", "RANGE", seq)
            values[f.name] = text_value == "1"
        else:
            values[f.name] = _parse_int(text_value, f"{cls.TYPE}.{f.name}", line, seq)
    try:
        return cls(seq=seq, **values)
    except ProtocolError as e:
        raise ProtocolError(f"{e}: {line!r}", e.reason, seq) from None


def _parse_int(text: str, name: str, line: bytes, seq: int | None) -> int:
    if not _INT.fullmatch(text):
        raise ProtocolError(f"{name} must be a canonical decimal integer, got {text!r}: {line!r}", "FRAME", seq)
    value = int(text)
    lo, hi = _RANGES[name.rpartition(".")[2]]
    if not lo <= value <= hi:
        raise ProtocolError(f"{name} must be in [{lo}, {hi}], got {value}: {line!r}", "RANGE", seq)
    return value


class LineReader:
    """Cuts a byte stream into frames. A line longer than ``MAX_FRAME`` is dropped up to its newline and
    reported as a ``ProtocolError``, so that noise cannot grow the buffer without bound."""

    def __init__(self):
        self._buf = bytearray()
        self._overlong = False

    def feed(self, data: bytes) -> list[bytes | ProtocolError]:
        """The complete lines in ``data`` (with what came before), each a frame to decode or, for an overlong
        line, the error to report. A cut frame stays buffered until its newline arrives."""
        self._buf += data
        out: list[bytes | ProtocolError] = []
        while True:
            i = self._buf.find(b"\n")
            if i < 0:
                if len(self._buf) > MAX_FRAME:
                    self._buf.clear()
                    self._overlong = True
                return out
            line = bytes(self._buf[: i + 1])
            del self._buf[: i + 1]
            if self._overlong or len(line) > MAX_FRAME:
                self._overlong = False
                out.append(ProtocolError(f"dropped a line longer than the {MAX_FRAME} bytes allowed"))
            else:
                out.append(line)
