"""``SerialDozer``: the prototype over a serial port, speaking ``protocol`` (see ``docs/hardware.md``).

Single-threaded on purpose: every call writes one frame and reads until its acknowledgement, processing the
firmware's heartbeats on the way, so there is no reader thread to race with. Safety does not depend on the host
keeping up: the firmware's own watchdog stops the motors when commands stop arriving.
"""

from __future__ import annotations

import time

from .driver import DozerDriver, EStopLatched, LinkLost, Limits, Sandbox, checked_real
from .protocol import (PROTOCOL_VERSION, SEQ_MAX, Ack, EStop, Heartbeat, Hello, HelloReply, LineReader, Nak,
                       ProtocolError, ResetEStop, SetVelocity, Stop, decode, encode)

_READ_SLICE = 0.01
"""Port read timeout (s): how often a wait looks at its deadline."""


class SerialDozer(DozerDriver):
    """The dozer on a serial link. ``port`` is a pyserial URL or device name (opened with
    ``serial.serial_for_url``) or an open pyserial-like port (``read``, ``write``, ``in_waiting``, ``timeout``,
    ``close``); the driver owns it from then on and closes it on ``close()``.

    Opening shakes hands: HELLO with this host's protocol version, refused unless the firmware speaks the same
    one; the reply gives the firmware's watchdog timeout and heartbeat period. Each frame then waits
    ``ack_timeout`` s for its ACK and is re-sent (with a new seq) up to ``retries`` times on a NAK or a timeout;
    after that, or without a heartbeat for ``heartbeat_timeout`` s (default: three announced periods, at least
    ``ack_timeout``), a best-effort STOP goes out and ``LinkLost`` is raised."""

    def __init__(self, port, *, limits: Limits | None = None, sandbox: Sandbox | None = None,
                 ack_timeout: float = 0.2, retries: int = 2, heartbeat_timeout: float | None = None,
                 baudrate: int = 115200):
        super().__init__(limits, sandbox)
        self.ack_timeout = checked_real(ack_timeout, "ack_timeout", 1e-3, 10.0)
        if not (isinstance(retries, int) and not isinstance(retries, bool) and 0 <= retries <= 10):
            raise ValueError(f"retries must be an integer in [0, 10], got {retries!r}")
        self.retries = retries
        if heartbeat_timeout is not None:
            heartbeat_timeout = checked_real(heartbeat_timeout, "heartbeat_timeout", 1e-3, 60.0)
        if isinstance(port, str):
            import serial  # pyserial loads on first use: only a link to a port needs it

            port = serial.serial_for_url(port, baudrate=baudrate, timeout=_READ_SLICE)
        elif not all(hasattr(port, a) for a in ("read", "write", "close")):
            raise ValueError(f"port must be a pyserial URL or an open pyserial port, got {type(port).__name__}")
        port.timeout = _READ_SLICE
        self._port = port
        self._reader = LineReader()
        self._seq = 0
        self._lost: str | None = None
        self.firmware_state: Heartbeat | None = None
        """The last heartbeat received: the firmware's uptime, motor velocities and e-stop latch."""
        self._last_heartbeat = time.monotonic()
        try:
            reply = self._transact(lambda seq: Hello(seq, PROTOCOL_VERSION), HelloReply, "HELLO")
            if reply.version != PROTOCOL_VERSION:
                raise ProtocolError(f"the firmware speaks protocol version {reply.version}, this host speaks "
                                    f"{PROTOCOL_VERSION}: update one of them", "VERSION")
        except BaseException:
            self._closed = True
            self._close_link()
            raise
        self.firmware_version = reply.version
        self.watchdog_timeout = reply.watchdog_ms / 1000
        self.heartbeat_timeout = heartbeat_timeout if heartbeat_timeout is not None else \
            max(3 * reply.heartbeat_ms / 1000, self.ack_timeout)
        self._last_heartbeat = time.monotonic()

    # ---- the hooks -------------------------------------------------------------------------------------
    def _send_velocity(self, units):
        ack = self._transact(lambda seq: SetVelocity(seq, *units), Ack, "VEL")
        return ack.left, ack.right, ack.blade

    def _send_stop(self):
        self._transact(Stop, Ack, "STOP")

    def _send_estop(self):
        self._transact(EStop, Ack, "ESTOP")

    def _send_reset(self):
        self._transact(ResetEStop, Ack, "RESET")

    def _stop_for_close(self):
        if self._lost is None:
            self._send_stop()
        else:  # already reported: one more try, quietly
            self._stop_best_effort()

    def _stop_best_effort(self):
        try:
            self._port.write(encode(Stop(self._next_seq())))
        except Exception:
            pass

    def _close_link(self):
        try:
            self._port.close()
        except Exception:
            pass

    def poll(self) -> None:
        """Read what arrived; raise ``LinkLost`` (after a best-effort stop) when the heartbeat is overdue."""
        with self._lock:
            self._check_open()
            self._check_link()
            self._read()
            self._check_heartbeat()

    # ---- the link --------------------------------------------------------------------------------------
    def _next_seq(self) -> int:
        """1 .. SEQ_MAX, wrapping; 0 is left for the firmware's NAK of a frame it could not read."""
        self._seq = self._seq % SEQ_MAX + 1
        return self._seq

    def _check_link(self) -> None:
        if self._lost is not None:
            raise LinkLost(f"the link was lost earlier ({self._lost}); close this driver and open a new one")

    def _check_heartbeat(self) -> None:
        if not hasattr(self, "heartbeat_timeout"):  # still shaking hands
            return
        silent = time.monotonic() - self._last_heartbeat
        if silent > self.heartbeat_timeout:
            self._lose(f"no firmware heartbeat for {silent:.3f} s (heartbeat_timeout {self.heartbeat_timeout} s)")

    def _lose(self, reason: str):
        self._lost = reason
        self._stop_best_effort()
        raise LinkLost(f"{reason}; a stop was sent (best effort) and the firmware's watchdog stops the motors")

    def _read(self) -> list:
        """Decoded firmware messages (and ProtocolErrors for lines that failed) that arrived within one read
        slice; heartbeats are taken in here."""
        try:
            data = self._port.read(max(1, getattr(self._port, "in_waiting", 0) or 0))
        except Exception as e:  # pyserial's SerialException, OSError, or a closed port
            self._lose(f"serial port failed: {type(e).__name__}: {e}")
        out = []
        for line in self._reader.feed(data or b""):
            if isinstance(line, ProtocolError):
                out.append(line)
                continue
            try:
                msg = decode(line, sender="firmware")
            except ProtocolError as e:
                out.append(e)
                continue
            if isinstance(msg, Heartbeat):
                self._last_heartbeat = time.monotonic()
                self.firmware_state = msg
                if msg.estop and not self._estopped:  # latched on the machine (its button, or a lost frame)
                    self._estopped = True
                    self._last_units = (0, 0, 0)
            out.append(msg)
        return out

    def _transact(self, make, expect: type, what: str):
        """Send ``make(seq)`` and return its ``expect`` reply; re-send on NAK or timeout, then lose the link."""
        self._check_link()
        self._read()
        self._check_heartbeat()
        problem = "no reply"
        for _ in range(1 + self.retries):
            seq = self._next_seq()
            try:
                self._port.write(encode(make(seq)))
            except Exception as e:
                self._lose(f"serial port failed: {type(e).__name__}: {e}")
            deadline = time.monotonic() + self.ack_timeout
            nak = None
            while nak is None and time.monotonic() < deadline:
                for msg in self._read():
                    if isinstance(msg, ProtocolError):
                        problem = f"unreadable reply: {msg}"
                    elif isinstance(msg, expect) and msg.seq == seq:
                        return msg
                    elif isinstance(msg, Nak) and msg.seq in (seq, 0):
                        nak = msg
                        break
                self._check_heartbeat()
            if nak is not None:
                if nak.reason == "ESTOP":
                    raise EStopLatched(f"the firmware refused {what}: its emergency stop is latched; "
                                       "call reset_estop() first")
                if nak.reason == "VERSION":
                    raise ProtocolError(f"the firmware refused protocol version {PROTOCOL_VERSION}", "VERSION")
                problem = f"NAK {nak.reason}"
        self._lose(f"no acknowledgement of {what} after {1 + self.retries} attempt(s) of {self.ack_timeout} s "
                   f"(last problem: {problem})")
