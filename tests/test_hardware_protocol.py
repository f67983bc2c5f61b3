"""The serial line protocol: round trips, and a strict parser that refuses every damaged frame."""

import pytest

from agpnet_taichi.hardware.protocol import (MAX_FRAME, Ack, EStop, Heartbeat, Hello, HelloReply, LineReader,
                                             Nak, ProtocolError, ResetEStop, SetVelocity, Stop, crc16, decode,
                                             encode)

MESSAGES = [Hello(1), SetVelocity(2, 1000, -1000, 0), Stop(3), EStop(65535), ResetEStop(0),
            HelloReply(1, 1, 500, 100), Ack(2, -5, 7, 0), Nak(0, "CRC"),
            Heartbeat(9, 4294967295, 1, -1, 0, True)]


def frame(payload: str, lead: str = "$") -> bytes:
    """A frame with a valid checksum around any payload, to reach the checks after the CRC."""
    return f"{lead}{payload}*{crc16(payload.encode()):04X}\n".encode()


def test_crc_check_value():
    assert crc16(b"123456789") == 0x29B1


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    line = encode(msg)
    assert line.endswith(b"\n") and len(line) <= MAX_FRAME
    assert decode(line) == msg
    assert decode(line.replace(b"\n", b"\r\n")) == msg  # a serial monitor's line ending


def test_wire_format():
    assert encode(SetVelocity(7, 250, -250, 0)) == frame("7,VEL,250,-250,0")
    assert encode(Heartbeat(1, 10, 0, 0, 0, False)) == frame("1,HB,10,0,0,0,0", "#")


GOOD = encode(SetVelocity(5, 100, 200, -300))


@pytest.mark.parametrize("line, reason, words", [
    (GOOD[:-1], "FRAME", "truncated"),                                # no terminator
    (GOOD[:12] + b"\n", "FRAME", "checksum"),                         # cut frame
    (GOOD[:10] + encode(Stop(6)), "CRC", "bad checksum"),              # cut frame run into the next one
    (GOOD.replace(b"100", b"101"), "CRC", "bad checksum"),             # corrupted field
    (GOOD.replace(b"*", b"*0"), "FRAME", "checksum"),                 # five hex digits
    (GOOD.lower(), "FRAME", "checksum"),                               # lower-case hex (and type)
    (b"\n", "FRAME", "printable"),
    (b"$1,VEL,1\x00,2,3*0000\n", "FRAME", "printable"),
    ("$1,VEL,é*0000\n".encode(), "FRAME", "printable"),
    (b"%" + GOOD[1:], "FRAME", "starts with"),
    (b"$" * (MAX_FRAME + 1) + b"\n", "FRAME", "longer"),
    (frame("5,VEL,100,200"), "FRAME", "takes 3 field"),                 # too few fields
    (frame("5,VEL,100,200,3,4"), "FRAME", "takes 3 field"),             # too many
    (frame("5,STOP,1"), "FRAME", "takes 0 field"),
    (frame("5,VEL,1001,0,0"), "RANGE", r"in \[-1000, 1000\]"),              # out of range
    (frame("65536,STOP"), "RANGE", r"seq must be in \[0, 65535\]"),
    (frame("5,VEL,+1,0,0"), "FRAME", "canonical"),
    (frame("5,VEL,01,0,0"), "FRAME", "canonical"),
    (frame("5,VEL,-0,0,0"), "FRAME", "canonical"),
    (frame("5,VEL,1.5,0,0"), "FRAME", "canonical"),
    (frame("5,VEL,,0,0"), "FRAME", "canonical"),
    (frame("5,FLY"), "TYPE", "unknown message type"),                   # unknown type
    (frame("5,ACK,0,0,0"), "TYPE", "unknown message type"),             # a firmware type from the host
    (frame("5"), "FRAME", "payload"),
    (frame("5,HB,1,0,0,0,2", "#"), "RANGE", "estop must be 0 or 1"),
    (frame("0,NAK,WHY", "#"), "RANGE", "reason must be one of"),
    (frame("1,HELLO,1,0,100", "#"), "RANGE", r"watchdog_ms must be in \[1, 60000\]"),
])
def test_bad_frames_are_refused(line, reason, words):
    with pytest.raises(ProtocolError, match=words) as info:
        decode(line)
    assert info.value.reason == reason


def test_seq_is_reported_once_the_checksum_holds():
    with pytest.raises(ProtocolError) as info:
        decode(frame("42,VEL,5000,0,0"))
    assert info.value.seq == 42
    with pytest.raises(ProtocolError) as info:
        decode(GOOD.replace(b"100", b"101"))
    assert info.value.seq is None


@pytest.mark.parametrize("sender, msg", [("host", Ack(1)), ("firmware", Stop(1))])
def test_wrong_direction_refused(sender, msg):
    with pytest.raises(ProtocolError, match="echo") as info:
        decode(encode(msg), sender=sender)
    assert info.value.reason == "TYPE"


@pytest.mark.parametrize("make, words", [
    (lambda: SetVelocity(1, 1001, 0, 0), r"VEL.left must be an integer in \[-1000, 1000\]"),
    (lambda: SetVelocity(1, 0.5, 0, 0), "VEL.left must be an integer"),
    (lambda: SetVelocity(1, True, 0, 0), "VEL.left must be an integer"),
    (lambda: Stop(-1), r"STOP.seq must be an integer in \[0, 65535\]"),
    (lambda: Heartbeat(1, 0, 0, 0, 0, 1), "estop must be a bool"),
    (lambda: Nak(1, "NOPE"), "reason must be one of"),
])
def test_bad_messages_cannot_be_built(make, words):
    with pytest.raises(ProtocolError, match=words):
        make()


def test_bad_arguments():
    with pytest.raises(ProtocolError, match="must be bytes"):
        decode("$1,STOP*0000\n")
    with pytest.raises(ValueError, match="sender must be one of"):
        decode(encode(Stop(1)), sender="me")
    with pytest.raises(ProtocolError, match="protocol message"):
        encode("STOP")


def test_line_reader_keeps_cut_frames_and_drops_overlong_lines():
    reader = LineReader()
    a, b = encode(Stop(1)), encode(EStop(2))
    assert reader.feed(a[:4]) == []
    assert reader.feed(a[4:] + b[:3]) == [a]
    out = reader.feed(b"x" * (2 * MAX_FRAME))
    assert out == []
    out = reader.feed(b"tail\n" + b)
    assert isinstance(out[0], ProtocolError) and "longer" in str(out[0])
    assert out[1:] == [b]
