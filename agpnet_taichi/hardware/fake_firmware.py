"""``FakeFirmware``: the firmware's side of the protocol in a thread, for tests and as the reference behaviour the
real firmware must match (``docs/hardware.md``):

- answers HELLO with its protocol version, watchdog timeout and heartbeat period (NAK VERSION on another one);
- applies VEL and acks the applied values; STOP and ESTOP zero the motors, ESTOP latches, RESET unlatches;
  VEL while latched gets NAK ESTOP;
- NAKs every frame it cannot accept with the reason (seq 0 when the frame itself was unreadable);
- sends a heartbeat every ``heartbeat_interval`` s;
- watchdog: zeroes the motors when no valid VEL arrived for ``watchdog_timeout`` s.

The host and this firmware run on the two ends of a pseudo-terminal (``pty_link``): pyserial's ``loop://`` is one
loopback in which each side would read its own frames and steal the other's.
"""

from __future__ import annotations

import os
import select
import threading
import time

from .protocol import (PROTOCOL_VERSION, Ack, EStop, Heartbeat, Hello, HelloReply, LineReader, Nak, ProtocolError,
                       ResetEStop, SetVelocity, Stop, decode, encode)


class FdPort:
    """A minimal pyserial-like port over a file descriptor (a pty's master end)."""

    def __init__(self, fd: int, timeout: float = 0.01):
        self.fd = fd
        self.timeout = timeout
        self.is_open = True

    def read(self, size: int = 1) -> bytes:
        ready, _, _ = select.select([self.fd], [], [], self.timeout)
        return os.read(self.fd, max(1, size)) if ready else b""

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            view = view[os.write(self.fd, view):]
        return len(data)

    def close(self) -> None:
        if self.is_open:
            self.is_open = False
            os.close(self.fd)


def pty_link(baudrate: int = 115200):
    """(host port, firmware port): a pyserial ``Serial`` on a pty's slave end and an ``FdPort`` on its master.
    POSIX only."""
    import serial  # pyserial loads on first use: only a link to a port needs it

    master, slave = os.openpty()
    try:
        host = serial.serial_for_url(os.ttyname(slave), baudrate=baudrate, timeout=0.01)
    finally:
        os.close(slave)  # pyserial holds its own descriptor, configured raw (no echo, no newline translation)
    return host, FdPort(master)


class FakeFirmware:
    """The firmware in a thread on ``port``. ``rx`` and ``tx`` (both True) cut its receive or transmit line
    when set False, for tests of a lost link; ``velocities``, ``estopped`` and ``watchdog_trips`` are its state."""

    def __init__(self, port, *, watchdog_timeout: float = 0.2, heartbeat_interval: float = 0.05,
                 version: int = PROTOCOL_VERSION):
        self.port = port
        self.watchdog_timeout = watchdog_timeout
        self.heartbeat_interval = heartbeat_interval
        self.version = version
        self.rx = True
        self.tx = True
        self.velocities = (0, 0, 0)
        self.estopped = False
        self.watchdog_trips = 0
        self.received: list = []
        """Every host message accepted, in order."""
        self.rejected: list[ProtocolError] = []
        """Every frame refused, with why."""
        self._lock = threading.Lock()
        self._reader = LineReader()
        self._start = time.monotonic()
        self._last_command = self._start
        self._next_heartbeat = self._start
        self._hb_seq = 0
        self._running = False
        self._thread: threading.Thread | None = None

    def start(self) -> "FakeFirmware":
        self._running = True
        self._thread = threading.Thread(target=self._loop, name="FakeFirmware", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread (the power stays on: the motor state is left as it was)."""
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def moving(self) -> bool:
        return any(self.velocities)

    # ---- the loop --------------------------------------------------------------------------------------
    def _loop(self) -> None:
        while self._running:
            try:
                data = self.port.read(256)
            except OSError:  # the other end went away
                data = b""
                time.sleep(0.01)
            if self.rx:
                for line in self._reader.feed(data):
                    self._handle(line)
            now = time.monotonic()
            with self._lock:
                if self.moving and now - self._last_command > self.watchdog_timeout:
                    self.velocities = (0, 0, 0)
                    self.watchdog_trips += 1
            if now >= self._next_heartbeat:
                self._next_heartbeat = now + self.heartbeat_interval
                self._hb_seq = self._hb_seq % 65535 + 1
                self._send(Heartbeat(self._hb_seq, int((now - self._start) * 1000) % 2**32, *self.velocities,
                                     estop=self.estopped))

    def _send(self, msg) -> None:
        if self.tx:
            try:
                self.port.write(encode(msg))
            except OSError:
                pass

    def _handle(self, line) -> None:
        try:
            if isinstance(line, ProtocolError):
                raise line
            msg = decode(line, sender="host")
        except ProtocolError as e:
            self.rejected.append(e)
            self._send(Nak(e.seq or 0, e.reason))
            return
        with self._lock:
            reply = self._apply(msg)
        self._send(reply)

    def _apply(self, msg):
        if isinstance(msg, Hello):
            if msg.version != self.version:
                self.rejected.append(ProtocolError(f"host protocol version {msg.version}", "VERSION", msg.seq))
                return Nak(msg.seq, "VERSION")
            self.received.append(msg)
            return HelloReply(msg.seq, self.version, max(1, round(self.watchdog_timeout * 1000)),
                              max(1, round(self.heartbeat_interval * 1000)))
        if isinstance(msg, SetVelocity):
            if self.estopped:
                self.rejected.append(ProtocolError("VEL while e-stop is latched", "ESTOP", msg.seq))
                return Nak(msg.seq, "ESTOP")
            self.velocities = (msg.left, msg.right, msg.blade)
            self._last_command = time.monotonic()
        elif isinstance(msg, (Stop, EStop)):
            self.velocities = (0, 0, 0)
            self.estopped = self.estopped or isinstance(msg, EStop)
        elif isinstance(msg, ResetEStop):
            self.estopped = False
        self.received.append(msg)
        return Ack(msg.seq, *self.velocities)
