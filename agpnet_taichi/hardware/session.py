"""Sessions: a record of a prototype run, everything sent and seen, for ``agpnet compare``.

A session holds the config needed to replay it and five timestamped streams:

- **steps** (T rows): the action (p, s) of each step, pixel indices of the view, or (-1, -1) where the legs were
  sent without an action; ``action_time`` is when the step began.
- **legs** (L rows): the legs sent, each with the step it belongs to (``leg_step`` in 0 .. T - 1), its start
  and end pose (x, y, yaw; m, rad) and whether the blade was down. A step with no legs ran none (a failed
  action).
- **commands** (C rows): the motor commands sent (left, right, blade; fractions of full speed) with their time
  and the step they belong to (-1 before the first step).
- **poses** (P rows): the measured poses (x, y, yaw) with their time and ``pose_after``: how many steps had
  ended when the pose was measured (0 .. T).
- **height maps** (M >= 1 rows): float32 (H, W) on the simulator's grid (rows along y, columns along x), with
  their time and ``map_after`` (0 .. T, like ``pose_after``). The first map is the initial state of a replay.

Optionally a ``target`` grade (H, W) float32 (the simulator's H_des). Times are seconds on one clock (any
epoch); each stream's times increase strictly, and ``pose_after``, ``map_after`` and ``leg_step`` never go
down. Row i of a stream belongs to step ``*_step[i]`` / came after ``*_after[i]`` steps.

One file per session, a compressed ``.npz`` that numpy alone can read, written atomically
(``io.atomic_write``): the arrays plus a ``meta`` entry of UTF-8 JSON with the format name and version, the
config (a full ``EnvConfig`` or a bare ``SimConfig``, in ``io.config_dict`` form), the SHA-256 of every
array, the counts and a free ``user`` object, as ``dataset.py`` does. ``load_session`` checks all of it.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..sim.config import SimConfig
from ..io import config_dict, config_difference, config_from_dict
from ..io import jsonable
from ..env import EnvConfig
from ..io import atomic_write, read_npz

FORMAT = "agpnet-session"
FORMAT_VERSION = 1
"""Bumped on any change to the arrays' names, dtypes, shapes or meaning; readers refuse versions they do not
know."""
META_KEY = "meta"

ARRAYS = {"actions": np.int64, "action_time": np.float64,
          "leg_step": np.int64, "leg_start": np.float64, "leg_end": np.float64, "leg_blade": np.bool_,
          "commands": np.float64, "command_time": np.float64, "command_step": np.int64,
          "poses": np.float64, "pose_time": np.float64, "pose_after": np.int64,
          "maps": np.float32, "map_time": np.float64, "map_after": np.int64}
"""Every array of a session file and its dtype; ``target`` (float32 (H, W)) is optional."""
OPTIONAL = {"target": np.float32}


def _config_meta(config) -> tuple[str, dict]:
    if isinstance(config, EnvConfig):
        return "EnvConfig", config_dict(config)
    if isinstance(config, SimConfig):
        return "SimConfig", jsonable(dataclasses.asdict(config), "config")
    raise ValueError(f"config must be an EnvConfig or a SimConfig, got {type(config).__name__}")


def _digest(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def _finite(name: str, value, shape: tuple) -> np.ndarray:
    a = np.asarray(value, np.float64)
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite numbers of shape {shape}, got {value!r}")
    return a


def _time(value) -> float:
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"t must be a finite time in seconds, got {value!r}")
    return float(_finite("t", value, ()))


# --------------------------------------------------------------------------------------------------------------
# The session in memory


@dataclass
class Session:
    """A loaded (or recorded) session; see the module docstring for the streams."""

    path: Path | None
    config: EnvConfig | SimConfig
    actions: np.ndarray
    action_time: np.ndarray
    leg_step: np.ndarray
    leg_start: np.ndarray
    leg_end: np.ndarray
    leg_blade: np.ndarray
    commands: np.ndarray
    command_time: np.ndarray
    command_step: np.ndarray
    poses: np.ndarray
    pose_time: np.ndarray
    pose_after: np.ndarray
    maps: np.ndarray
    map_time: np.ndarray
    map_after: np.ndarray
    target: np.ndarray | None = None
    meta: dict = field(default_factory=dict, repr=False)

    @property
    def sim_config(self) -> SimConfig:
        return self.config.sim if isinstance(self.config, EnvConfig) else self.config

    @property
    def steps(self) -> int:
        """How many steps (T)."""
        return len(self.actions)

    def legs(self, step: int) -> list[tuple[np.ndarray, np.ndarray, bool]]:
        """The legs sent in ``step``: (start, end, blade_down) each."""
        rows = np.flatnonzero(self.leg_step == step)
        return [(self.leg_start[r], self.leg_end[r], bool(self.leg_blade[r])) for r in rows]

    def arrays(self) -> dict[str, np.ndarray]:
        out = {name: getattr(self, name) for name in ARRAYS}
        if self.target is not None:
            out["target"] = self.target
        return out


def _bad_factory(path):
    where = "session" if path is None else str(path)

    def bad(what: str) -> ValueError:
        return ValueError(f"{where}: {what}")

    return bad


def check_session(s: Session) -> None:
    """Shapes, dtypes, values and time order of every stream; a ValueError naming the file and the problem."""
    bad = _bad_factory(s.path)
    a = s.arrays()
    for name, dtype in {**ARRAYS, **OPTIONAL}.items():
        if name in a and a[name].dtype != dtype:
            raise bad(f"array {name!r} must be {np.dtype(dtype)}, got {a[name].dtype}")
    shape = s.sim_config.shape
    t, n_legs, c, p, m = (len(a[k]) for k in ("actions", "leg_step", "commands", "poses", "maps"))
    expected = {"actions": (t, 2), "action_time": (t,), "leg_step": (n_legs,), "leg_start": (n_legs, 3),
                "leg_end": (n_legs, 3), "leg_blade": (n_legs,), "commands": (c, 3), "command_time": (c,),
                "command_step": (c,), "poses": (p, 3), "pose_time": (p,), "pose_after": (p,),
                "maps": (m, *shape), "map_time": (m,), "map_after": (m,)}
    if s.target is not None:
        expected["target"] = shape
    for name, want in expected.items():
        if a[name].shape != want:
            raise bad(f"{name} must have shape {want} (the site is {shape} cells), got {a[name].shape}")
    if m < 1:
        raise bad("the session holds no height map: at least one (the initial state) is needed")
    for name in ("action_time", "leg_start", "leg_end", "commands", "command_time", "poses", "pose_time", "maps",
                 "map_time") + (("target",) if s.target is not None else ()):
        if not np.all(np.isfinite(a[name])):
            raise bad(f"{name} must be finite (no NaN or infinity)")
    for name in ("action_time", "command_time", "pose_time", "map_time"):
        if np.any(np.diff(a[name]) <= 0):
            k = int(np.flatnonzero(np.diff(a[name]) <= 0)[0])
            raise bad(f"{name} must increase strictly: row {k + 1} ({a[name][k + 1]!r} s) is not after row {k} "
                      f"({a[name][k]!r} s)")
    if np.any(a["actions"] < -1) or np.any((a["actions"] == -1) != (a["actions"][:, ::-1] == -1)):
        raise bad("actions must be pixel indices >= 0, or (-1, -1) for a step without an action")
    if isinstance(s.config, EnvConfig) and a["actions"].size and a["actions"].max() >= s.config.observation.pixels:
        raise bad(f"actions must be pixel indices in [0, {s.config.observation.pixels}) of the config's view")
    for name, low, high in (("leg_step", 0, t - 1), ("command_step", -1, t - 1), ("pose_after", 0, t),
                            ("map_after", 0, t)):
        v = a[name]
        if v.size and (v.min() < low or v.max() > high):
            raise bad(f"{name} must lie in [{low}, {high}] for {t} steps, got [{v.min()}, {v.max()}]")
        if np.any(np.diff(v) < 0):
            raise bad(f"{name} must not decrease (the rows are in time order)")
    width, height = s.sim_config.extent
    for name in ("leg_start", "leg_end", "poses"):
        v = a[name]
        if v.size and (v[:, 0].min() < 0 or v[:, 0].max() > width or v[:, 1].min() < 0 or v[:, 1].max() > height):
            raise bad(f"{name} must lie in the site: x in [0, {width:g}] m and y in [0, {height:g}] m")
    if c and np.abs(a["commands"]).max() > 1:
        raise bad("commands must be fractions of full speed in [-1, 1]")
    if isinstance(s.config, SimConfig) and t:
        planned = (a["actions"][:, 0] >= 0) & ~np.isin(np.arange(t), a["leg_step"])
        if planned.any():
            raise bad(f"step {int(np.flatnonzero(planned)[0])} has an action but no legs: planning its legs needs "
                      "an EnvConfig (the view), not a bare SimConfig")


# --------------------------------------------------------------------------------------------------------------
# Writing


def save_session(path, session: Session, user: dict | None = None) -> Path:
    """Check ``session`` and write it to ``path`` atomically; returns the path."""
    if not isinstance(path, (str, os.PathLike)) or Path(path).is_dir():
        raise ValueError(f"path must be a file path (str or os.PathLike, not a folder), got {path!r}")
    session = dataclasses.replace(session, path=Path(path))
    check_session(session)
    kind, cfg = _config_meta(session.config)
    arrays = {k: np.ascontiguousarray(v) for k, v in session.arrays().items()}
    header = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "agpnet_version": __version__,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "config_kind": kind, "config": cfg,
        "sha256": {name: _digest(a) for name, a in arrays.items()},
        "counts": {"steps": session.steps, "legs": len(session.leg_step), "commands": len(session.commands),
                   "poses": len(session.poses), "maps": len(session.maps)},
        "user": jsonable(dict(session.meta.get("user", {}) if user is None else user), "user"),
    }
    blob = np.frombuffer(json.dumps(header, allow_nan=False).encode("utf-8"), np.uint8)

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to a bare name
            np.savez_compressed(f, **arrays, **{META_KEY: blob})

    return atomic_write(path, write)


class SessionRecorder:
    """Records a run in memory, stream by stream, and ``save()``s it atomically to ``path``.

    ``begin_step(t, action=None)`` opens step k (k = 0, 1, ...); ``leg``, ``command`` belong to the open step
    (a command before the first step gets step -1); ``pose`` and ``height_map`` record how many steps had ended:
    those begun, less the open one until ``end_step()`` closes it. Times are seconds and must increase within
    each stream; bad values raise ValueError at once, so nothing unsavable is kept."""

    def __init__(self, path, config, target=None, user: dict | None = None):
        if not isinstance(path, (str, os.PathLike)):
            raise ValueError(f"path must be a str or os.PathLike, got {path!r}")
        _config_meta(config)
        self.path, self.config = Path(path), config
        self.sim_config = config.sim if isinstance(config, EnvConfig) else config
        self.target = None if target is None else self._map("target", target)
        self.user = {} if user is None else jsonable(dict(user), "user")
        self._rows: dict[str, list] = {name: [] for name in ARRAYS}
        self._open = False

    def _map(self, name, h) -> np.ndarray:
        a = np.asarray(h, np.float64)
        if a.shape != self.sim_config.shape or not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be finite heights (m) of shape {self.sim_config.shape} (the site), "
                             f"got shape {a.shape}")
        return a.astype(np.float32)

    def _stamp(self, stream: str, t) -> float:
        t = _time(t)
        times = self._rows[stream]
        if times and t <= times[-1]:
            raise ValueError(f"t must increase within {stream}: {t!r} s is not after {times[-1]!r} s")
        return t

    @property
    def steps(self) -> int:
        return len(self._rows["actions"])

    def _ended(self) -> int:
        return self.steps - (1 if self._open else 0)

    def begin_step(self, t, action=None) -> int:
        """Open the next step at time ``t``, with its action (p, s) or None; returns its index."""
        if self._open:
            self.end_step()
        a = (-1, -1) if action is None else tuple(int(v) for v in np.asarray(action).ravel())
        if len(a) != 2 or (action is not None and min(a) < 0):
            raise ValueError(f"action must be two pixel indices (p, s) >= 0 or None, got {action!r}")
        self._rows["action_time"].append(self._stamp("action_time", t))
        self._rows["actions"].append(a)
        self._open = True
        return self.steps - 1

    def end_step(self) -> None:
        self._open = False

    def leg(self, start, end, blade_down: bool) -> None:
        """A leg sent in the open step: poses (x, y, yaw) in m and rad."""
        if not self._open:
            raise ValueError("leg() needs an open step: call begin_step() first")
        self._rows["leg_step"].append(self.steps - 1)
        self._rows["leg_start"].append(_finite("start", start, (3,)))
        self._rows["leg_end"].append(_finite("end", end, (3,)))
        self._rows["leg_blade"].append(bool(blade_down))

    def command(self, t, left, right, blade) -> None:
        """A motor command sent at ``t``: fractions of full speed in [-1, 1]."""
        v = _finite("command", (left, right, blade), (3,))
        if np.abs(v).max() > 1:
            raise ValueError(f"command velocities must lie in [-1, 1], got {tuple(v)}")
        self._rows["command_time"].append(self._stamp("command_time", t))
        self._rows["commands"].append(v)
        self._rows["command_step"].append(self.steps - 1)  # the last step begun; -1 before the first

    def pose(self, t, pose) -> None:
        """A measured pose (x, y, yaw) at ``t``."""
        p = _finite("pose", pose, (3,))
        self._rows["pose_time"].append(self._stamp("pose_time", t))
        self._rows["poses"].append(p)
        self._rows["pose_after"].append(self._ended())

    def height_map(self, t, heights) -> None:
        """A measured height map (m) at ``t`` on the simulator's grid, stored as float32."""
        h = self._map("heights", heights)
        self._rows["map_time"].append(self._stamp("map_time", t))
        self._rows["maps"].append(h)
        self._rows["map_after"].append(self._ended())

    def session(self) -> Session:
        shape = self.sim_config.shape
        empty = {"actions": (0, 2), "leg_start": (0, 3), "leg_end": (0, 3), "commands": (0, 3), "poses": (0, 3),
                 "maps": (0, *shape)}
        arrays = {name: (np.array(rows, dtype) if rows else np.zeros(empty.get(name, (0,)), dtype))
                  for (name, dtype), rows in zip(ARRAYS.items(), self._rows.values())}
        return Session(path=self.path, config=self.config, **arrays, target=self.target,
                       meta={"user": self.user})

    def save(self) -> Path:
        """Write everything recorded so far to ``path`` (atomically; the file is whole or not there)."""
        return save_session(self.path, self.session(), self.user)


# --------------------------------------------------------------------------------------------------------------
# Reading


def load_session(path) -> Session:
    """Read and validate the session at ``path``: format, version, digests, dtypes, shapes, time order and at
    least one height map. Every problem, a file cut short or corrupted included, is a ValueError naming the
    file."""
    path = Path(path)
    bad = _bad_factory(path)
    if not path.is_file():
        raise bad("no such session file")
    arrays, meta = read_npz(path, FORMAT, FORMAT_VERSION, ARRAYS, bad, optional=OPTIONAL, kind="session",
                            meta_key=META_KEY)
    for key, kind in (("config_kind", str), ("config", dict), ("sha256", dict), ("counts", dict), ("user", dict)):
        if not isinstance(meta.get(key), kind):
            raise bad(f"meta[{key!r}] must be a {kind.__name__}, got {type(meta.get(key)).__name__}")
    digests = meta["sha256"]
    if sorted(digests) != sorted(arrays):
        raise bad(f"the digests name arrays {sorted(digests)}, the file holds {sorted(arrays)}")
    for name, a in arrays.items():
        if digests[name] != _digest(a):
            raise bad(f"array {name!r} does not match its SHA-256 digest: the file is corrupted")

    classes = {"EnvConfig": EnvConfig, "SimConfig": SimConfig}
    if meta["config_kind"] not in classes:
        raise bad(f"meta config_kind must be one of {sorted(classes)}, got {meta['config_kind']!r}")
    try:
        config = config_from_dict(classes[meta["config_kind"]], meta["config"], "config")
    except (ValueError, TypeError) as err:
        raise bad(f"the stored config does not rebuild: {err}") from err
    diff = config_difference(meta["config"], _config_meta(config)[1])
    if diff:
        raise bad(f"the stored config does not rebuild exactly ({diff})")
    session = Session(path=path, config=config, **{k: arrays[k] for k in ARRAYS}, target=arrays.get("target"),
                      meta=meta)
    check_session(session)
    counts = meta["counts"]
    actual = {"steps": session.steps, "legs": len(session.leg_step), "commands": len(session.commands),
              "poses": len(session.poses), "maps": len(session.maps)}
    if counts != actual:
        raise bad(f"meta counts {counts} do not match the arrays {actual}")
    return session


__all__ = ["ARRAYS", "FORMAT", "FORMAT_VERSION", "Session", "SessionRecorder", "check_session", "load_session",
           "save_session"]
