"""SnP, the rule-based expert (after Hirayama et al. 2019): detect the piles, push the lane ahead far enough
for its soil to fill the ground below the target, then start the next push behind the lane with the most soil.

SnP works on the agent's own observation (the ego view, dozer facing up), so it runs where a learner runs
(vector envs, noisy wrappers) and its actions are the ones a learner imitates. Everything is in view pixels:
pixel (R, C) is the down-sampled block of the view, row 0 the farthest ahead; the dozer's reference point is at
view coordinates ``ObservationConfig.dozer_view`` and its blade's cutting edge ``blade_offset`` ahead.

1. Detection (OpenCV): dH per pixel is channel 0 times ``dh_range``; pixels above ``threshold`` are soil to
   move; a closing joins a pile's pixels, connected components (8-connected) are the piles, and a component
   with less than ``min_volume`` of soil above the target is noise.
2. The push p (``push``, ``best_push``): along any of the view's four axes (a map turned by k quarter turns
   makes each a push "up"), in a lane of the blade's width. The load takes the lane's soil and fills the room
   below the target it passes (at 1 / ``fill_margin``); the push ends past the lane's last soil once the load
   is spent, or at the lane's last pixel in the site. The push that places the most soil wins.
3. The next start s (``plan_start``): with the maps as the push will leave them (``after``), the start of the
   push that would place the most soil, its blade's edge one pixel short of the lane's nearest soil; soil just
   behind the machine draws it back; with nothing to place, s explores or stays (``stay_pixel``).
4. With nothing this plan can place from where the machine stands, p is the nearest pile's centre (the greedy
   rule, ``nearest_pile_pixel``).

See docs/snp.md for the choices and the measured results.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_MIN_THRESHOLD = 1e-4
APPROACH_SHARE = 0.5
"""Soil behind the machine, nearer than a push ahead could start in view, is worth this share of its volume
when choosing s: backing up towards it comes before a push that places less."""
MIN_PUSH_ROWS = 3
"""The blade's edge passes at least this many pixel rows in a push: shorter pushes (a push backwards from
where the machine stands reaches barely past the view's edge) only shuffle soil and make SnP loop."""


@dataclass(frozen=True)
class SnPConfig:
    threshold: float = 0.005
    """dH (m, mean over a pixel) above which a pixel holds soil to move."""
    min_volume: float = 0.002
    """Soil above the target (m^3) that makes a detected component a pile."""
    fill_margin: float = 1.25
    """The load fills only 1 / fill_margin of the room below the target it passes (the rest of the lane's
    room is missed: the load is narrower than the lane, and some of it spills); > 0."""

    def __post_init__(self) -> None:
        for name, low in (("threshold", _MIN_THRESHOLD), ("min_volume", 0.0), ("fill_margin", 1e-3)):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= low):
                raise ValueError(f"snp.{name} must be a finite number >= {low:g}, got {value!r}")


@dataclass(frozen=True)
class Geometry:
    """The numbers SnP needs from the environment's config, in view pixels."""

    rows: int
    cols: int
    pixel_m: float
    """Side of one down-sampled pixel (m)."""
    dh_range: float
    dozer: tuple[float, float]
    """The dozer's reference point in pixel units (continuous: pixel (R, C) spans [R, R+1) x [C, C+1))."""
    blade_ahead: float
    """Pixels from the reference point to the blade's cutting edge."""
    half_lane_width: float
    """Half the blade's width in pixels."""

    @classmethod
    def of(cls, env_config) -> Geometry:
        obs, sim = env_config.observation, env_config.sim
        rows, cols = obs.pixel_grid
        pixel_m = obs.block * sim.cell_size
        r0, c0 = obs.dozer_view
        return cls(rows, cols, pixel_m, obs.dh_range, (r0 / obs.block, c0 / obs.block),
                   sim.machine.blade_offset / pixel_m, sim.machine.blade.width / 2 / pixel_m)

    def index(self, row: int, col: int) -> int:
        return int(row) * self.cols + int(col)

    @property
    def dozer_pixel(self) -> tuple[int, int]:
        """The pixel the reference point lies in (or whose top-left corner it is)."""
        return (min(int(math.floor(self.dozer[0])), self.rows - 1), min(int(math.floor(self.dozer[1])), self.cols - 1))


INSIDE_SHARE = 0.4
"""A pixel counts as in the site when less than this share of it is outside: along a straight border, its
centre (where p or s would put the machine) is then inside, and soil along the border stays reachable."""


def soil_map(obs: np.ndarray, geometry: Geometry) -> tuple[np.ndarray, np.ndarray]:
    """(dH in m per pixel, pixels in the site) of one env's observation (C, rows, cols)."""
    return obs[0].astype(np.float64) * geometry.dh_range, obs[1] < INSIDE_SHARE


def detect_piles(obs: np.ndarray, geometry: Geometry, config: SnPConfig) -> tuple[np.ndarray, int]:
    """Label image (rows, cols) int32 of the piles (0 none, 1..n) and n: threshold on dH, closing, connected
    components, small components dropped."""
    import cv2  # loads on first use: `import agpnet_taichi.policies` (SnP, the parsers) goes without it

    dh, inside = soil_map(obs, geometry)
    mask = ((dh > config.threshold) & inside).astype(np.uint8)
    # A symmetric (3 x 3 cross) closing joins a pile's pixels without shifting them, as an even kernel would.
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, cross) & (dh > 0) & inside
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    excess = np.clip(dh, 0, None) * geometry.pixel_m**2
    volumes = np.bincount(labels.ravel(), weights=excess.ravel(), minlength=n)
    keep = np.flatnonzero(volumes >= config.min_volume)
    keep = keep[keep > 0]
    relabel = np.zeros(n, np.int32)
    relabel[keep] = np.arange(1, len(keep) + 1)
    return relabel[labels], len(keep)


def rotate_point(row: float, col: float, k: int, size: int) -> tuple[float, float]:
    """Continuous pixel coordinates of a point after ``np.rot90(map, k)`` of a square map of side ``size``."""
    for _ in range(k % 4):
        row, col = size - col, row
    return row, col


@dataclass(frozen=True)
class Push:
    """A push straight "up" in a map rotated by ``k`` quarter turns: its start (the reference point, in
    continuous pixel coordinates of the rotated map), the row its blade's edge stops at, and the soil it places
    below the target (m^3)."""

    k: int
    start: tuple[float, float]
    stop_row: int
    placed: float
    carried: float
    lane: slice
    rows: np.ndarray


def nearest_pile_pixel(labels: np.ndarray, n: int, obs: np.ndarray, geometry: Geometry) -> int | None:
    """The pixel of the soil-weighted centre of the detected pile nearest the reference point, None with no
    pile: the greedy baseline's push destination, and SnP's when its own plan finds nothing to place."""
    if n == 0:
        return None
    g = geometry
    weight = np.clip(soil_map(obs, g)[0], 0, None)
    rows, cols = np.mgrid[0 : g.rows, 0 : g.cols] + 0.5
    best, best_d = None, math.inf
    for k in range(1, n + 1):
        w = np.where(labels == k, weight, 0.0)
        r, c = (rows * w).sum() / w.sum(), (cols * w).sum() / w.sum()
        d = math.hypot(r - g.dozer[0], c - g.dozer[1])
        if d < best_d:
            best, best_d = g.index(min(int(r), g.rows - 1), min(int(c), g.cols - 1)), d
    return best


class SnPPolicy:
    """The rule-based expert; ``act(obs)`` takes a batch (B, C, rows, cols) and returns actions (B, 2).

    Pushes go along the view's four axes: ahead, back or to either side (the first leg turns the machine to
    face p); a map turned by k quarter turns makes each of them a push "up"."""

    name = "snp"

    def __init__(self, env_config, config: SnPConfig | None = None):
        self.geometry = Geometry.of(env_config)
        if self.geometry.rows != self.geometry.cols:
            raise ValueError(f"SnP needs a square view, got {self.geometry.rows} x {self.geometry.cols} pixels")
        self.config = SnPConfig() if config is None else config

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs)
        return np.array([self.act_one(o) for o in obs], np.int64).reshape(len(obs), 2)

    def act_one(self, obs: np.ndarray) -> tuple[int, int]:
        g = self.geometry
        labels, n = detect_piles(obs, g, self.config)
        dh, inside = soil_map(obs, g)
        soil = np.where(labels > 0, np.clip(dh, 0, None), 0.0) * g.pixel_m**2
        room = np.where(inside, np.clip(-dh, 0, None), 0.0) * g.pixel_m**2
        maps = (soil, room, inside)
        # The reference point sits on a pixel corner and p is a pixel's centre: the push runs along the pixel
        # column on either side of it, the lanes plan_start weighs.
        here = [rotate_point(*g.dozer, k, g.rows) for k in range(4)]
        push = self.best_push([self.push(maps, k, (r, c + side)) for k, (r, c) in enumerate(here)
                               for side in (-0.5, 0.5)])
        if push is None:  # nothing this plan can place from here: push into the nearest pile, as greedy does
            nearest = nearest_pile_pixel(labels, n, obs, g)
            return (self.stay_pixel(inside) if nearest is None else nearest), self.plan_start(maps, explore=True)
        p = self.pixel_of(push, push.stop_row + g.blade_ahead)
        soil, room = self.after(push, soil, room)
        return p, self.plan_start((soil, room, inside))

    def pixel_of(self, push: Push, row: float) -> int:
        """The pixel index, in the view, of the point on the push's centre line at ``row`` (rotated map)."""
        g = self.geometry
        r, c = rotate_point(row, push.start[1], -push.k, g.rows)
        r = min(max(int(math.floor(r)), 0), g.rows - 1)
        c = min(max(int(math.floor(c)), 0), g.cols - 1)
        return g.index(r, c)

    def lane(self, centre: float) -> slice:
        """Pixel columns whose centres the blade covers when the reference point runs along column ``centre``."""
        hw = self.geometry.half_lane_width
        lo, hi = int(math.ceil(centre - hw - 0.5)), int(math.ceil(centre + hw - 0.5))
        return slice(max(lo, 0), min(hi, self.geometry.cols))

    def push(self, maps, k: int, start: tuple[float, float]) -> Push | None:
        """The push "up" from ``start`` in the maps turned by k quarter turns, or None when it places nothing:
        walking ahead of the blade's edge, the load takes the lane's soil and fills the room it passes, and the
        push stops past the lane's last soil once the load is spent, or at the lane's last pixel in the site."""
        g = self.geometry
        soil, room, inside = (np.rot90(m, k) for m in maps)
        ref_row, centre = start
        rows = np.arange(min(int(math.ceil(ref_row - g.blade_ahead)) - 1, g.rows - 1), -1, -1)
        col = int(math.floor(centre))
        if len(rows) == 0 or not 0 <= col < g.cols:
            return None
        lane = self.lane(centre)
        lane_soil, lane_room = soil[rows, lane].sum(axis=1), room[rows, lane].sum(axis=1)
        lane_in = inside[rows, col]
        if not lane_soil.any() or not lane_in[0]:
            return None
        last_in = int(np.argmin(lane_in)) - 1 if not lane_in.all() else len(rows) - 1
        has = np.flatnonzero(lane_soil[: last_in + 1] > 0)
        if len(has) == 0:
            return None
        last = int(has.max())
        # The load fills the room it passes, a row at a time, at 1 / fill_margin of the room (Lindley's
        # recursion: load_r = max(load_(r-1) + soil_r - room_r / fill_margin, 0)).
        x = np.cumsum(lane_soil - lane_room / self.config.fill_margin)
        load = x - np.minimum(np.minimum.accumulate(x), 0.0)
        carried = np.cumsum(lane_soil)
        i = np.arange(len(rows))
        enough = np.flatnonzero((i > last) & (i <= last_in) & (load <= self.config.min_volume))
        if last_in < MIN_PUSH_ROWS - 1:
            return None
        stop = max(int(enough[0]) if len(enough) else last_in, MIN_PUSH_ROWS - 1)
        placed = float(carried[stop] - load[stop])
        if k == 0 and not len(enough) and last_in == len(rows) - 1 and rows[-1] == 0:
            # A push ahead whose lane leaves the view still in the site: its room beyond is unseen, so count the
            # load as placeable there (the next actions, from further ahead, will see it). Only ahead: the
            # view reaches far there, while behind and to the sides a push would end at the view's edge.
            placed = float(carried[stop])
        if placed <= self.config.min_volume:
            return None
        return Push(k, (ref_row, centre), int(rows[stop]), placed, float(carried[stop]), lane, rows[: stop + 1])

    @staticmethod
    def best_push(pushes) -> Push | None:
        pushes = [p for p in pushes if p is not None]
        return max(pushes, key=lambda p: p.placed) if pushes else None

    def after(self, push: Push, soil: np.ndarray, room: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The soil and room maps as the push leaves them: the lane's soil taken, its room filled by what was
        placed, and what the room could not hold left where the push ends."""
        s, r = np.rot90(soil, push.k).copy(), np.rot90(room, push.k).copy()
        lane_room = r[push.rows, push.lane].sum()
        s[push.rows, push.lane] = 0.0
        r[push.rows, push.lane] *= 1 - min(push.placed / max(lane_room, 1e-12), 1.0)
        width = max(push.lane.stop - push.lane.start, 1)
        s[push.stop_row, push.lane] += max(push.carried - push.placed, 0.0) / width
        return np.rot90(s, -push.k), np.rot90(r, -push.k)

    def plan_start(self, maps, explore: bool = False) -> int:
        """The pixel of s: the start, in any of the four directions, of the push that would place the most soil
        below the target, its blade's edge one pixel short of the lane's nearest soil (ties: the nearest start);
        the dozer's own pixel when no push would place any."""
        g = self.geometry
        soil = maps[0]
        best, best_key = None, None
        for k in range(4):
            rot_soil, rot_in = np.rot90(soil, k), np.rot90(maps[2], k)
            dr, dc = rotate_point(*g.dozer, k, g.rows)
            for col in range(g.cols):
                column = rot_soil[:, self.lane(col + 0.5)].sum(axis=1)
                if not column.any():
                    continue
                nearest = int(np.flatnonzero(column > 0).max())
                s_row = min(int(math.floor(nearest + 1 + g.blade_ahead)), g.rows - 1)
                if not rot_in[s_row, col]:
                    continue
                push = self.push(maps, k, (s_row + 0.5, col + 0.5))
                behind = column[int(math.ceil(s_row + 0.5 - g.blade_ahead)):].sum()
                if k == 0 and s_row == g.rows - 1 and behind * APPROACH_SHARE > (push.placed if push else 0.0):
                    # The soil lies too close behind for a push ahead to start in view: back up towards it.
                    push = Push(0, (s_row + 0.5, col + 0.5), s_row, float(behind * APPROACH_SHARE), 0.0,
                                slice(0, 0), np.zeros(0, int))
                if push is None:
                    continue
                key = (-round(push.placed, 6), abs(col + 0.5 - dc) + abs(s_row + 0.5 - dr))
                if best_key is None or key < best_key:
                    best, best_key = push, key
        if best is not None:
            return self.pixel_of(best, best.start[0])
        # No push would place soil: when nothing was pushed either, look for soil out of view, behind first (the
        # view reaches less far behind than ahead), then ahead; else stay close.
        dr, dc = g.dozer_pixel
        if explore:
            column = np.flatnonzero(maps[2][:, dc])
            behind, ahead = column[column > dr], column[column < dr - 1]
            if len(behind) and behind.max() >= g.rows - 1:
                return g.index(int(behind.max()), dc)
            if len(ahead) and ahead.min() == 0:
                return g.index(int(ahead.min()), dc)
        return self.stay_pixel(maps[2])

    def stay_pixel(self, inside: np.ndarray) -> int:
        """Of the four pixels around the reference point (it sits on their shared corner), the one nearest the
        middle of the part of the site in view: the shortest move that keeps the machine away from the border."""
        g = self.geometry
        dr, dc = g.dozer_pixel
        rows, cols = np.nonzero(inside)
        middle = (rows.mean() + 0.5, cols.mean() + 0.5) if len(rows) else g.dozer
        near = [(r, c) for r in (dr - 1, dr) for c in (dc - 1, dc) if 0 <= r < g.rows and 0 <= c < g.cols]
        return g.index(*min(near, key=lambda rc: math.hypot(rc[0] + 0.5 - middle[0], rc[1] + 0.5 - middle[1])))
