"""``ReplayDozer``: a recorded list of legs and velocity commands (``SimDozer.log``), saved atomically as JSON
and played back into a driver: legs through ``run_leg`` (a ``SimDozer``), commands through ``command``.

Minimal: it replays what was sent, not what was measured (the sessions of ``hardware.session`` hold the poses and
height maps)."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

FORMAT = "agpnet-replay-1"


def _entry(e) -> tuple:
    """Validate one entry: ("leg", start, end, blade_down) or ("command", left, right, blade)."""
    if isinstance(e, (list, tuple)) and len(e) == 4 and e[0] == "leg":
        start, end = (np.asarray(p, np.float64) for p in e[1:3])
        if start.shape == end.shape == (3,) and np.all(np.isfinite(start)) and np.all(np.isfinite(end)) \
                and isinstance(e[3], bool):
            return ("leg", start, end, e[3])
    if isinstance(e, (list, tuple)) and len(e) == 4 and e[0] == "command":
        v = e[1:]
        if all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and -1 <= x <= 1
               for x in v):
            return ("command", *(float(x) for x in v))
    raise ValueError(f"a replay entry must be ('leg', start (3,), end (3,), blade_down) or ('command', left, "
                     f"right, blade) with velocities in [-1, 1], got {e!r}")


class ReplayDozer:
    """Plays ``entries`` (e.g. ``SimDozer.log``) into a driver, in order."""

    def __init__(self, entries):
        self.entries = [_entry(e) for e in entries]

    def play(self, driver) -> list:
        """Send every entry to ``driver``; returns what each returned (``LegResult`` or ``Applied``). Stops the
        motors at the end, and on any error before it propagates."""
        out = []
        try:
            for e in self.entries:
                out.append(driver.run_leg(*e[1:]) if e[0] == "leg" else driver.command(*e[1:]))
        finally:
            try:
                driver.stop()
            except Exception:
                pass
        return out

    def save(self, path) -> Path:
        """Write the entries as JSON, atomically (a temporary file renamed over ``path``)."""
        path = Path(path)
        rows = [[e[0], e[1].tolist(), e[2].tolist(), e[3]] if e[0] == "leg" else list(e) for e in self.entries]
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as f:
                json.dump({"format": FORMAT, "entries": rows}, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path) -> ReplayDozer:
        """Read a file ``save`` wrote; a file cut short or of another format raises ``ValueError``."""
        text = Path(path).read_text()
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not a complete replay file (cut short?): {err}") from err
        if not (isinstance(data, dict) and data.get("format") == FORMAT and isinstance(data.get("entries"), list)):
            raise ValueError(f"{path}: not a replay file of format {FORMAT!r}")
        return cls(data["entries"])
