"""The lightweight backend: the paper-level model in numpy, a readable reference and a speed baseline.

Gaussian piles on a height field. A forward blade-down leg pushes the soil above the target ahead of the blade:
``lines`` lanes across the blade, each at most a cell wide and parallel to its heading, carry loads of their own;
the blade passes each swept cell in turn, its lane's load takes the soil above the target and fills the room below
it (Lindley's recursion, a prefix sum and a running minimum per lane: a straight leg of the whole batch is a few
numpy calls, with no loop over sub-steps or envs). Where the leg ends, the load is left as one Gaussian pile
ahead of the blade, wide enough that its steepest slope is the angle of repose (``pile_sigma``). The forward
speed falls with the load carried, by the Taichi backend's formula (``forward_speed``). No slippage, no
particles, no track limit on the cutting edge. Heights are integer quanta as in the Taichi backend, so both
conserve mass exactly and can be compared cell by cell.
"""

from __future__ import annotations

import numpy as np

from ...kernels.types import COL_ACTIVE, COL_ADVANCE, COL_CX, COL_CY, COL_FX, COL_FY
from ..config import SimConfig
from ..observation import observe_numpy
from ..piles import REACH_SIGMAS, WEIGHT_SCALE, Stamp
from ..substeps import LegPlan


class LightBackend:
    name = "light"
    arch = "numpy"

    def __init__(self, config: SimConfig, num_envs: int):
        self.config = config
        self.num_envs = num_envs
        self.h = np.zeros((num_envs, *config.shape), np.int64)
        self.target = np.zeros_like(self.h)
        self._net: np.ndarray | None = None
        """Scratch of net height changes over a leg (``_moved``), zero between legs."""

    def set_quanta(self, q: np.ndarray, envs: np.ndarray) -> None:
        self.h[envs] = q

    def get_quanta(self) -> np.ndarray:
        return self.h.astype(np.int32)

    def set_target(self, q: np.ndarray, envs: np.ndarray) -> None:
        self.target[envs] = q

    def get_target(self) -> np.ndarray:
        return self.target.astype(np.int32)

    def particle_state(self) -> dict:
        return {}

    def load_particle_state(self, s: dict) -> None:
        pass

    def add_stamps(self, stamps: list[Stamp], envs: np.ndarray) -> None:
        for s, b in zip(stamps, envs):
            self.h[b, s.row: s.row + s.quanta.shape[0], s.col: s.col + s.quanta.shape[1]] += s.quanta

    def sum_quanta(self) -> np.ndarray:
        return self.h.sum(axis=(1, 2))

    def particle_quanta(self) -> np.ndarray:
        return np.zeros(self.num_envs, np.int64)

    def sum_above(self, target_q: np.ndarray | None, offset: int = 0) -> tuple[np.ndarray, np.ndarray]:
        excess = self.h - (self.target if target_q is None else target_q)  # one temporary, clipped in place
        excess -= offset
        np.maximum(excess, 0, out=excess)
        flat = excess.reshape(self.num_envs, -1)
        return flat.sum(axis=1), np.count_nonzero(flat, axis=1).astype(np.int64)

    def max_slope(self) -> np.ndarray:
        h = self.h
        d = [np.abs(np.diff(h, axis=2)).max(axis=(1, 2), initial=0),
             np.abs(np.diff(h, axis=1)).max(axis=(1, 2), initial=0),
             np.abs(h[:, 1:, 1:] - h[:, :-1, :-1]).max(axis=(1, 2), initial=0) / np.sqrt(2),
             np.abs(h[:, 1:, :-1] - h[:, :-1, 1:]).max(axis=(1, 2), initial=0) / np.sqrt(2)]
        return np.max(d, axis=0).astype(np.float32)

    def observe(self, poses: np.ndarray, obs_config, envs: np.ndarray) -> np.ndarray:
        """The ego-centric observation (K, 2, m >> N, n >> N) float32 of envs (K,) at their poses (K, 3), in
        numpy (the reference implementation of the Taichi kernel)."""
        every = len(envs) == self.num_envs and np.array_equal(envs, np.arange(self.num_envs))
        h, t = (self.h, self.target) if every else (self.h[envs], self.target[envs])
        return observe_numpy(h, t, poses, obs_config, self.config.cell_size, self.config.quantum)

    def settle(self, max_sweeps: int, window=None) -> int:
        return 0  # the paper's model has no slippage

    def drive(self, plan: LegPlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A leg of every env at once. Its grading part is cut into pieces of constant heading (one for a straight
        leg, one per sub-step while the blade turns), each swept for the whole batch by ``_sweep``; the load left
        at the end becomes a pile (``_leave_pile``). Returns the graded time, the moved quanta and no spill."""
        num_envs = self.num_envs
        elapsed, moved = np.zeros(num_envs), np.zeros(num_envs, np.int64)
        envs = np.flatnonzero(plan.grading)
        if envs.size == 0:
            return elapsed, moved, np.zeros(num_envs, np.int64)
        table = plan.substeps[:, envs].astype(np.float64).transpose(1, 0, 2)  # (E, n, 8)
        active = table[..., COL_ACTIVE] > 0  # a prefix of the sub-steps
        heading = table[..., [COL_FX, COL_FY]]
        turned = np.zeros(active.shape, bool)
        turned[:, 1:] = np.any(heading[:, 1:] != heading[:, :-1], axis=-1)
        piece = np.cumsum(turned, axis=1)
        pieces = np.where(active, piece, -1).max(axis=1) + 1
        load = np.zeros((envs.size, self.lines), np.int64)
        changes = []
        for p in range(int(pieces.max())):
            mine = np.flatnonzero(pieces > p)
            here = active[mine] & (piece[mine] == p)
            first = table[mine, here.argmax(axis=1)]
            count = here.sum(axis=1)
            load[mine], carried, cells, delta = self._sweep(envs[mine], first[:, [COL_CX, COL_CY]],
                                                            first[:, [COL_FX, COL_FY]], first[:, COL_ADVANCE], count,
                                                            load[mine])
            elapsed[envs[mine]] += graded_time(self.config, first[:, COL_ADVANCE], carried, count)
            changes.append((cells, delta))
        last = table[np.arange(envs.size), active.sum(axis=1) - 1]
        changes.append(self._leave_pile(envs, last[:, [COL_CX, COL_CY]], last[:, [COL_FX, COL_FY]],
                                        load.sum(axis=1)))
        return elapsed, self._moved(changes), np.zeros(num_envs, np.int64)

    @property
    def lines(self) -> int:
        """Lanes across the blade, each at most a cell wide, that carry loads of their own."""
        return int(np.ceil(self.config.machine.blade.width / self.config.cell_size))

    def _sweep(self, envs, edge, heading, advance, count, load):
        """One piece for envs ``envs`` (E,): from the cutting edge ``edge`` (E, 2) of its first sub-step, along
        ``heading`` (E, 2), ``count`` (E,) sub-steps of ``advance`` (E,) m, with lane loads ``load`` (E, lines).

        The swept cells are those whose centres (v ahead of the first edge, u to its side) have
        -advance < v <= (count - 1) advance and |u| <= W / 2, the union of the sub-steps' bands; sub-step
        ceil(v / advance) passes them. Each lane takes its cells in order of v, and the load follows Lindley's
        recursion L = max(L + h - target, 0), the cell keeping h - (L - L_before): with S the lane's prefix sum
        of h - target from its load, L = S - min(0, running minimum of S). Returns the lane loads after the
        piece, the load carried after each sub-step (E, max count; float, whole quanta), and the cells' flat
        indices and changes."""
        c = self.config
        dx, half, lines = c.cell_size, c.machine.blade.width / 2, self.lines
        nrow, ncol = c.shape
        cx, cy, fx, fy = edge[:, 0], edge[:, 1], heading[:, 0], heading[:, 1]
        lo, hi = -advance, (count - 1) * advance
        # Candidate cells: per row of the swept rectangle, the columns between its sides, one cell of margin.
        corner_v = np.stack([lo, lo, hi, hi], axis=1)
        corner_u = np.array([-half, half, -half, half])
        ys = cy[:, None] + corner_v * fy[:, None] + corner_u * fx[:, None]
        i0 = np.clip(np.floor(ys.min(axis=1) / dx - 0.5), 0, nrow).astype(np.int64)
        i1 = np.clip(np.ceil(ys.max(axis=1) / dx - 0.5) + 1, 0, nrow).astype(np.int64)
        rows = i0[:, None] + np.arange(max(int((i1 - i0).max()), 1))
        py = (rows + 0.5) * dx - cy[:, None]
        v_lo, v_hi = _span(fx[:, None], lo[:, None] - py * fy[:, None], hi[:, None] - py * fy[:, None])
        u_lo, u_hi = _span(-fy[:, None], -half - py * fx[:, None], half - py * fx[:, None])
        x_lo, x_hi = cx[:, None] + np.maximum(v_lo, u_lo), cx[:, None] + np.minimum(v_hi, u_hi)
        j0 = np.clip(np.floor(x_lo / dx - 0.5), 0, ncol).astype(np.int64)
        j1 = np.clip(np.ceil(x_hi / dx - 0.5) + 1, 0, ncol).astype(np.int64)
        width = np.where(rows < i1[:, None], np.maximum(j1 - j0, 0), 0).ravel()
        run = np.repeat(np.arange(width.size), width)
        k = run // rows.shape[1]
        i = rows.ravel()[run]
        j = j0.ravel()[run] + np.arange(run.size) - np.repeat(np.cumsum(width) - width, width)
        px, py = (j + 0.5) * dx - cx[k], (i + 0.5) * dx - cy[k]
        v, u = px * fx[k] + py * fy[k], -px * fy[k] + py * fx[k]
        swept = (v > lo[k]) & (v <= hi[k]) & (np.abs(u) <= half)
        k, i, j, v, u = k[swept], i[swept], j[swept], v[swept], u[swept]
        lane = k * lines + np.clip(np.floor((u + half) * (lines / (2 * half))), 0, lines - 1).astype(np.int64)
        order = np.lexsort((v, lane))
        k, i, j, v, lane = k[order], i[order], j[order], v[order], lane[order]
        cells = (envs[k] * nrow + i) * ncol + j
        flat_h = self.h.reshape(-1)
        excess = flat_h[cells] - self.target.reshape(-1)[cells]
        # Each lane's cells in a row of its own, in order of v; zeros after its last cell change nothing.
        per_lane = np.bincount(lane, minlength=load.size)
        pos = np.arange(lane.size) - (np.cumsum(per_lane) - per_lane)[lane]
        s = np.zeros((load.size, max(int(per_lane.max()), 1)), np.int64)
        s[lane, pos] = excess
        s = np.cumsum(s, axis=1) + load.reshape(-1, 1)
        after = s - np.minimum(np.minimum.accumulate(s, axis=1), 0)
        gained = after[lane, pos] - np.where(pos > 0, after[lane, pos - 1], load.reshape(-1)[lane])
        flat_h[cells] -= gained
        steps = int(count.max())
        sub = np.clip(np.ceil(v / advance[k]), 0, count[k] - 1).astype(np.int64)
        per_step = np.bincount(k * steps + sub, weights=gained, minlength=count.size * steps).reshape(-1, steps)
        carried = load.sum(axis=1)[:, None] + np.cumsum(per_step, axis=1)
        return after[:, -1].reshape(load.shape), carried, cells, -gained

    def _leave_pile(self, envs, edge, heading, quanta):
        """Leave ``quanta`` (E,) of load as a Gaussian pile of sigma ``pile_sigma`` centred ``PILE_AHEAD`` sigmas
        ahead of the cutting edge ``edge`` (E, 2) along ``heading`` (E, 2), kept that far inside the site;
        quantized exactly as the scenario's piles (``piles``). Returns the cells' flat indices and quanta."""
        c = self.config
        dx, (nrow, ncol) = c.cell_size, c.shape
        some = quanta > 0
        if not some.any():
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        envs, edge, heading, quanta = envs[some], edge[some], heading[some], quanta[some]
        sigma = pile_sigma(c, quanta * c.quantum_volume)
        extent = np.array(c.extent)
        margin = np.minimum(PILE_AHEAD * sigma[:, None], extent / 2)
        centre = np.clip(edge + PILE_AHEAD * sigma[:, None] * heading, margin, extent - margin)
        reach = REACH_SIGMAS * sigma
        i0 = np.clip(np.floor((centre[:, 1] - reach) / dx), 0, nrow).astype(np.int64)
        i1 = np.clip(np.ceil((centre[:, 1] + reach) / dx) + 1, 0, nrow).astype(np.int64)
        j0 = np.clip(np.floor((centre[:, 0] - reach) / dx), 0, ncol).astype(np.int64)
        j1 = np.clip(np.ceil((centre[:, 0] + reach) / dx) + 1, 0, ncol).astype(np.int64)
        size = (int((i1 - i0).max()), int((j1 - j0).max()))
        i = i0[:, None, None] + np.arange(size[0])[:, None]
        j = j0[:, None, None] + np.arange(size[1])
        inside = (i < i1[:, None, None]) & (j < j1[:, None, None])
        r2 = ((j + 0.5) * dx - centre[:, 0, None, None]) ** 2 + ((i + 0.5) * dx - centre[:, 1, None, None]) ** 2
        weights = np.where(inside, np.rint(WEIGHT_SCALE * np.exp(-0.5 * r2 / sigma[:, None, None] ** 2)), 0)
        cum = np.cumsum(weights.reshape(envs.size, -1).astype(np.int64), axis=1)
        total = cum[:, -1:]
        if total.max() >= 1 << 31:  # W^2 would overflow int64: exact Python integers
            cum, total = cum.astype(object), total.astype(object)
        whole, rest = np.divmod(quanta[:, None], total)  # N c / W = whole c + rest c / W, and rest c < W^2
        floors = (whole * cum + (rest * cum) // total).astype(np.int64)
        share = np.diff(floors, axis=1, prepend=0).reshape(weights.shape)
        cells = ((envs[:, None, None] * nrow + np.minimum(i, nrow - 1)) * ncol + np.minimum(j, ncol - 1))[inside]
        self.h.reshape(-1)[cells] += share[inside]
        return cells, share[inside]

    def _moved(self, changes) -> np.ndarray:
        """Half the sum of |height change| per env over the leg, from the changes (cells, delta) of its parts,
        each part's cells distinct: a running sum of |net change| that adds each part's difference."""
        if self._net is None:
            self._net = np.zeros(self.h.size, np.int64)
        net, per_cell = self._net, self.config.shape[0] * self.config.shape[1]
        moved = np.zeros(self.num_envs)
        for cells, delta in changes:
            old = net[cells]
            net[cells] = old + delta
            moved += np.bincount(cells // per_cell, weights=np.abs(old + delta) - np.abs(old), minlength=self.num_envs)
        for cells, _ in changes:
            net[cells] = 0
        return moved.astype(np.int64) // 2


PILE_AHEAD = 2.0
"""How far ahead of the cutting edge the centre of the pile a push leaves lies, in sigmas: 98 % of the pile ahead
of the blade, and its edge no higher than 14 % of the peak."""


def pile_sigma(config: SimConfig, volume) -> np.ndarray:
    """The sigma (m) of the Gaussian pile of ``volume`` m^3 that a push leaves: a Gaussian of volume V is
    V / (2 pi sigma^2) high and steepest at r = sigma, with slope V exp(-1/2) / (2 pi sigma^3); this is the
    sigma that makes that the tangent of the angle of repose, and at least one cell (so that the quantized pile
    is the sampled Gaussian: its steps between cells are then at most that slope)."""
    v = np.asarray(volume, np.float64)
    return np.maximum(config.cell_size, np.cbrt(v * np.exp(-0.5) / (2 * np.pi * np.tan(config.repose_angle))))


def forward_speed(config: SimConfig, load_volume) -> np.ndarray:
    """The forward speed (m/s) with ``load_volume`` m^3 on the blade, the Taichi backend's torque limit: from
    ``machine.forward_speed`` empty down to ``machine.loaded_speed`` at the J1265 capacity and beyond."""
    m = config.machine
    share = np.minimum(1.0, np.asarray(load_volume, np.float64) / m.blade.j1265_capacity)
    return m.forward_speed - (m.forward_speed - m.loaded_speed) * share


def graded_time(config: SimConfig, advance, carried, count) -> np.ndarray:
    """Time (s) per env of ``count`` (E,) sub-steps of ``advance`` (E,) m, with ``carried`` (E, >= count)
    quanta on the blade after each: the sum of advance / speed, in order (the same sum at any batch size)."""
    dt = advance[:, None] / forward_speed(config, carried * config.quantum_volume)
    dt = np.where(np.arange(dt.shape[1]) < count[:, None], dt, 0.0)
    return np.cumsum(dt, axis=1)[:, -1]


def _span(alpha, a, b):
    """The interval of X with a < alpha X <= b (closed, a cell of margin is added by the caller), per element;
    all X or none where alpha is 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        p, q = a / alpha, b / alpha
    lo, hi = np.minimum(p, q), np.maximum(p, q)
    flat = alpha == 0
    holds = (a <= 0) & (b >= 0)
    return np.where(flat, np.where(holds, -np.inf, np.inf), lo), np.where(flat, np.where(holds, np.inf, -np.inf), hi)
