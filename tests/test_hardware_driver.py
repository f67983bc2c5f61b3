"""The driver's safety rules, and SerialDozer against the fake firmware in a thread on the other end of a pty."""

import math
import os
import time

import pytest

from agpnet_taichi.hardware import (Applied, DozerDriver, EStopLatched, FakeFirmware, HardwareError, Limits,
                                    LinkLost, OutsideSandbox, ProtocolError, Sandbox, SerialDozer, pty_link)
from agpnet_taichi.hardware.protocol import Ack, HelloReply, SetVelocity, Stop, crc16, encode

pytestmark = pytest.mark.skipif(os.name != "posix", reason="the fake firmware runs on a pty")
FREE = Limits(max_acceleration=math.inf)


def wait_for(condition, timeout=2.0):
    """Poll ``condition`` until it holds or ``timeout`` s pass; its last value."""
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.005)
    return condition()


@pytest.fixture
def link():
    """(host port, firmware port), closed after the test."""
    host, fw_port = pty_link()
    yield host, fw_port
    host.close()
    fw_port.close()


def open_pair(link, firmware=FakeFirmware, limits=FREE, **fw_kw):
    host, fw_port = link
    fw = firmware(fw_port, **{"watchdog_timeout": 0.4, "heartbeat_interval": 0.03, **fw_kw}).start()
    return SerialDozer(host, limits=limits, ack_timeout=0.25, retries=1), fw


@pytest.fixture
def pair(link):
    dozer, fw = open_pair(link)
    yield dozer, fw
    dozer.close()
    fw.stop()


# ---- the rules, on a backend that only records -------------------------------------------------------------
class Recorder(DozerDriver):
    def __init__(self, **kw):
        self.now = 0.0
        super().__init__(clock=lambda: self.now, **kw)
        self.sent = []

    def _send_velocity(self, units):
        self.sent.append(units)
        return units

    def _send_stop(self):
        self.sent.append("stop")

    def _send_estop(self):
        self.sent.append("estop")

    def _send_reset(self):
        self.sent.append("reset")


def test_limits_clamp_velocity_and_acceleration():
    d = Recorder(limits=Limits(max_velocity=(0.5, 0.5, 1.0), max_acceleration=(1.0, 1.0, math.inf),
                               max_interval=0.1), watchdog_timeout=0.5)
    a = d.command(0.9, -0.05, -1.0)  # from rest: at most 1.0 * 0.1 per command
    assert a == Applied(0.1, -0.05, -1.0, requested=(0.9, -0.05, -1.0), clamped=("left",))
    d.now = 0.05
    assert d.command(0.9, 0.0, 0.3).values == (0.15, 0.0, 0.3)
    d.now = 0.35  # a pause is credited with max_interval only
    assert d.command(0.9, 0.0, 0.3).values == (0.25, 0.0, 0.3)
    d.now = 0.45
    assert d.command(0.9, 0.0, 0.3).values == (0.35, 0.0, 0.3)
    d.now = 0.55
    a = d.command(0.9, 0.0, 0.3)
    assert a.values == (0.45, 0.0, 0.3) and a.clamped == ("left",)
    d.now = 0.65
    a = d.command(0.9, 0.0, 0.3)
    assert a.values == (0.5, 0.0, 0.3) and a.clamped == ("left",)  # the velocity limit
    d.now = 1.5  # past the firmware's watchdog: the motors are at rest again, so the ramp starts from zero
    assert d.command(0.5, 0.0, 0.0).values == (0.1, 0.0, 0.0)
    d.stop()
    assert d.command(0.0, 0.0, 0.0).clamped == ()
    assert d.sent[-2:] == ["stop", (0, 0, 0)]


def test_rounding_to_wire_units_is_not_clamping():
    d = Recorder(limits=FREE)
    a = d.command(0.3, 0.1234, -0.0004)
    assert a.values == (0.3, 0.123, 0.0) and a.clamped == ()
    assert d.sent == [(300, 123, 0)]


@pytest.mark.parametrize("args, words", [
    ((math.nan, 0, 0), r"left must be a finite number in \[-1.0, 1.0\]"),
    ((0, math.inf, 0), r"right must be a finite number in \[-1.0, 1.0\]"),
    ((0, 0, 1.5), r"blade must be a finite number in \[-1.0, 1.0\]"),
    (("0.1", 0, 0), r"left must be a real number in \[-1.0, 1.0\]"),
    ((0, True, 0), r"right must be a real number"),
    ((0, 0, None), r"blade must be a real number"),
])
def test_bad_commands_raise_before_anything_is_sent(args, words):
    d = Recorder()
    with pytest.raises(ValueError, match=words):
        d.command(*args)
    assert d.sent == []


@pytest.mark.parametrize("make, words", [
    (lambda: Limits(max_velocity=0), r"max_velocity\[left\] must be a finite number in \[1e-09, 1.0\]"),
    (lambda: Limits(max_velocity=(1, 1)), "max_velocity must be one number or three"),
    (lambda: Limits(max_acceleration=(1, -1, 1)), r"max_acceleration\[right\] must be a number"),
    (lambda: Limits(max_interval=math.nan), "max_interval must be a finite number"),
    (lambda: Sandbox(1, 0, 0, 1), "x0 < x1 and y0 < y1"),
    (lambda: Sandbox(0, 0, math.inf, 1), "x1 must be a finite number"),
    (lambda: Recorder(limits="fast"), "limits must be a Limits"),
    (lambda: Recorder(watchdog_timeout=0), "watchdog_timeout must be a finite number"),
])
def test_bad_settings(make, words):
    with pytest.raises(ValueError, match=words):
        make()


def test_estop_latches_until_reset():
    d = Recorder(limits=FREE)
    d.command(0.5, 0.5, 0)
    d.estop()
    with pytest.raises(EStopLatched, match="reset_estop"):
        d.command(0.1, 0.1, 0)
    assert d.sent == [(500, 500, 0), "estop"]
    d.reset_estop()
    assert d.command(0.1, 0.1, 0).values == (0.1, 0.1, 0.0)


def test_sandbox():
    d = Recorder(sandbox=Sandbox(0.0, 0.0, 2.0, 1.0))
    d.check_target(1.0, 1.0)
    with pytest.raises(OutsideSandbox, match=r"outside the sandbox x in \[0.0, 2.0\]"):
        d.check_target(2.01, 0.5)
    with pytest.raises(ValueError, match="y must be a finite number"):
        d.check_target(1.0, math.nan)
    with pytest.raises(OutsideSandbox, match="no sandbox configured"):
        Recorder().check_target(0.0, 0.0)


def test_a_failed_send_stops_and_close_is_idempotent():
    class Failing(Recorder):
        def _send_velocity(self, units):
            raise OSError("cable")

    d = Failing()
    with pytest.raises(OSError):
        d.command(0.1, 0.1, 0)
    assert d.sent == ["stop"]
    d.close()
    d.close()
    assert d.sent == ["stop", "stop"]
    with pytest.raises(HardwareError, match="closed"):
        d.command(0, 0, 0)


# ---- SerialDozer and the fake firmware ---------------------------------------------------------------------
def test_commands_acknowledged_with_applied_values(pair):
    dozer, fw = pair
    assert dozer.firmware_version == 1 and dozer.watchdog_timeout == 0.4
    a = dozer.command(0.25, -0.5, 1.0)
    assert a.values == (0.25, -0.5, 1.0) and a.clamped == ()
    assert fw.velocities == (250, -500, 1000)
    assert isinstance(fw.received[-1], SetVelocity)
    dozer.stop()
    assert fw.velocities == (0, 0, 0)
    assert wait_for(lambda: dozer.poll() or dozer.firmware_state.left == 0)


def test_firmware_limit_is_reported_as_clamping(link):
    class Capped(FakeFirmware):
        def _apply(self, msg):
            if isinstance(msg, SetVelocity):
                msg = SetVelocity(msg.seq, min(msg.left, 300), msg.right, msg.blade)
            return super()._apply(msg)

    dozer, fw = open_pair(link, Capped)
    with dozer:
        a = dozer.command(0.5, 0.5, 0)
        assert a.values == (0.3, 0.5, 0.0) and a.clamped == ("left",)
    fw.stop()


def test_watchdog_stops_the_motors(pair):
    dozer, fw = pair
    dozer.command(0.5, 0.5, 0.2)
    for _ in range(4):  # commands that keep coming keep the motors running
        time.sleep(0.03)
        dozer.command(0.5, 0.5, 0.2)
    assert fw.velocities == (500, 500, 200) and fw.watchdog_trips == 0
    t = time.monotonic()
    assert wait_for(lambda: fw.velocities == (0, 0, 0))
    assert fw.watchdog_trips == 1 and time.monotonic() - t >= 0.3


def test_estop_latches_on_the_firmware(pair):
    dozer, fw = pair
    dozer.command(0.5, 0.5, 0)
    dozer.estop()
    assert fw.estopped and fw.velocities == (0, 0, 0)
    with pytest.raises(EStopLatched):
        dozer.command(0.5, 0.5, 0)
    assert fw.velocities == (0, 0, 0)
    dozer.reset_estop()
    assert not fw.estopped
    dozer.command(0.5, 0.5, 0)
    assert fw.velocities == (500, 500, 0)


def test_estop_latched_on_the_machine_is_honoured(pair):
    dozer, fw = pair
    with fw._lock:  # its button
        fw.estopped, fw.velocities = True, (0, 0, 0)
    with pytest.raises(EStopLatched):
        dozer.command(0.5, 0.5, 0)
    assert dozer.estopped and fw.velocities == (0, 0, 0)


def checksummed(payload: str) -> bytes:
    return f"${payload}*{crc16(payload.encode()):04X}\n".encode()


@pytest.mark.parametrize("line, reason", [
    (encode(SetVelocity(9, 500, 500, 0))[:-1] + encode(Stop(10)), "CRC"),   # cut frame run into the next
    (encode(SetVelocity(9, 500, 500, 0)).replace(b"500", b"900", 1), "CRC"),  # corrupted
    (b"$9,VEL,500,500,0\n", "FRAME"),                                           # no checksum
    (checksummed("9,VEL,5000,0,0"), "RANGE"),
    (checksummed("9,JUMP"), "TYPE"),
    (encode(Ack(9)), "TYPE"),                                                   # a firmware frame
    (b"$" + b"9" * 100 + b"\n", "FRAME"),                                       # overlong
])
def test_firmware_refuses_bad_frames(link, line, reason):
    host, fw_port = link
    with FakeFirmware(fw_port, heartbeat_interval=10.0) as fw:
        host.write(line)
        assert wait_for(lambda: fw.rejected)
        assert fw.rejected[0].reason == reason and fw.velocities == (0, 0, 0)
        host.write(encode(SetVelocity(11, 100, 100, 0)))  # the link recovers at the next good frame
        assert wait_for(lambda: fw.velocities == (100, 100, 0))


@pytest.mark.parametrize("damage", [
    lambda f: f[:-1],                               # the terminator lost: runs into the next frame
    lambda f: f.replace(b",", b";", 1),             # corrupted: bad checksum
    lambda f: f[:5] + b"\n",                        # cut
])
def test_host_refuses_bad_replies(link, damage):
    class Noisy(FakeFirmware):
        def _send(self, msg):
            if self.tx and isinstance(msg, Ack):
                self.port.write(damage(encode(msg)))
            else:
                super()._send(msg)

    dozer, fw = open_pair(link, Noisy)
    with pytest.raises(LinkLost, match="no acknowledgement of VEL after 2 attempt.*unreadable reply"):
        dozer.command(0.5, 0.5, 0)
    dozer.close()
    fw.stop()


def test_a_lost_ack_is_retried(link):
    class Lossy(FakeFirmware):
        dropped = 0

        def _send(self, msg):
            if isinstance(msg, Ack) and not self.dropped:
                self.dropped += 1
                return
            super()._send(msg)

    dozer, fw = open_pair(link, Lossy)
    with dozer:
        assert dozer.command(0.2, 0.2, 0).values == (0.2, 0.2, 0.0)
        assert [type(m).__name__ for m in fw.received[-2:]] == ["SetVelocity", "SetVelocity"]
    fw.stop()


def test_receive_line_cut_raises_link_lost_and_the_watchdog_stops(pair):
    dozer, fw = pair
    dozer.command(0.5, 0.5, 0)
    fw.rx = False
    with pytest.raises(LinkLost, match="no acknowledgement of VEL"):
        dozer.command(0.5, 0.5, 0)
    assert wait_for(lambda: fw.velocities == (0, 0, 0)) and fw.watchdog_trips == 1
    with pytest.raises(LinkLost, match="lost earlier"):
        dozer.command(0.1, 0.1, 0)


def test_transmit_line_cut_raises_link_lost_and_sends_a_stop(link):
    dozer, fw = open_pair(link, watchdog_timeout=30.0)  # so that only the host's stop can stop the motors
    dozer.command(0.5, 0.5, 0)
    fw.tx = False
    with pytest.raises(LinkLost):
        dozer.command(0.5, 0.5, 0)
    assert wait_for(lambda: fw.velocities == (0, 0, 0)) and fw.watchdog_trips == 0
    dozer.close()  # already reported: closes quietly
    fw.stop()


def test_missing_heartbeat_raises_link_lost(link):
    dozer, fw = open_pair(link, watchdog_timeout=30.0)
    dozer.command(0.5, 0.5, 0)
    fw.tx = False
    time.sleep(dozer.heartbeat_timeout + 0.02)
    with pytest.raises(LinkLost, match="no firmware heartbeat"):
        dozer.poll()
    assert wait_for(lambda: fw.velocities == (0, 0, 0))
    dozer.close()
    fw.stop()


def test_closed_port_raises_link_lost(link):
    dozer, fw = open_pair(link)
    dozer.command(0.5, 0.5, 0)
    fw.stop()
    link[1].close()  # the firmware's end goes away
    with pytest.raises(LinkLost):
        dozer.command(0.5, 0.5, 0)
    dozer.close()


def test_context_exit_stops_the_motors_on_an_exception(link):
    dozer, fw = open_pair(link, watchdog_timeout=30.0)
    with pytest.raises(RuntimeError, match="controller crashed"):
        with dozer:
            dozer.command(0.5, 0.5, 0.5)
            raise RuntimeError("controller crashed")
    assert fw.velocities == (0, 0, 0) and isinstance(fw.received[-1], Stop)
    assert dozer.closed and not link[0].is_open
    fw.stop()


@pytest.mark.parametrize("firmware_version, words", [(2, "refused protocol version 1"),
                                                     ("reply 2", "firmware speaks protocol version 2")])
def test_version_mismatch_refused(link, firmware_version, words):
    class Newer(FakeFirmware):  # answers HELLO with its own version instead of refusing it
        def _apply(self, msg):
            return HelloReply(msg.seq, 2, 200, 30)

    firmware = Newer if firmware_version == "reply 2" else FakeFirmware
    host, fw_port = link
    with firmware(fw_port, version=2) as fw:
        with pytest.raises(ProtocolError, match=words):
            SerialDozer(host, ack_timeout=0.1)
        assert not host.is_open
        assert fw.velocities == (0, 0, 0)


def test_loopback_port_is_recognised():
    with pytest.raises(LinkLost, match="no acknowledgement of HELLO.*looped-back port"):
        SerialDozer("loop://", ack_timeout=0.05, retries=0)


def test_bad_serial_settings(link):
    with pytest.raises(ValueError, match=r"retries must be an integer in \[0, 10\]"):
        SerialDozer(link[0], retries=-1)
    with pytest.raises(ValueError, match="ack_timeout must be a finite number"):
        SerialDozer(link[0], ack_timeout=math.nan)
    with pytest.raises(ValueError, match="port must be a pyserial URL or an open pyserial port"):
        SerialDozer(42)
