"""8-neighbour angle-of-repose slippage, Jacobi style, in two passes over a snapshot; monotone, exact in quanta.

The excess of cell a over neighbour n is ``e_an = h_a - h_n - thr`` (thr the stable height difference at the
neighbour's distance: dx along axes, sqrt(2) dx along diagonals) and its drop ``d_an = h_a - h_n``; a's
receivers are the n with e_an > 0, its donors the n with e_na > 0.

1. Rates and shares, from the heights within one cell. A cell's rate is ``r_a = (m_a / 2) / sum_n e_an`` with
   ``m_a = min(max_n e_an, min_n d_an)`` over its receivers (m shrunk a little, ``_shrunk``): it offers half of
   its largest excess (thermal-erosion relaxation, so a tall column falls in a few sweeps) but never more than
   half of its smallest drop, shared in proportion to the excesses; the offer along a pair is ``q_an =
   floor(e_an * r_a)`` whole quanta. A cell's share is ``S_n = ONE`` where ``U_n = sum_a floor(e_an / 2)`` over
   its donors is within ``cap_n = floor(min_a d_an / 2)``, else ``floor(cap_n * ONE / U_n)`` (``ONE =
   2**SHARE_BITS``): as a receiver it takes at most half of its smallest drop to a donor.
2. Apply: the pair moves ``t_an = floor(q_an * S_n / ONE)``; each cell gathers its inflows and outflows from
   that same integer expression, so no atomics are needed, mass is exact, and the result does not depend on the
   order of cells or threads. Where neither cap binds this is the plain rule floor(e_an r_a).

Why it is monotone (no cell passes a cell it traded with). The donor: with m shrunk, the float products stay
below their exact values however they round, so ``out_a <= sum_n q_an < m_a / 2 <= d_an / 2`` for each of its
receivers, and r_a < 1/2, so ``q_an <= floor(e_an / 2)``. The receiver, in integers: ``in_n = sum_a floor(q_an
S_n / ONE) <= S_n U_n / ONE <= cap_n <= d_an / 2`` for each of its donors. If t_an > 0, n is one of a's
receivers and a one of n's donors, so out_a + in_n <= d_an and h'_a - h'_n = d_an - out_a - in_n + in_a + out_n
>= 0: the donor ends no lower than the receiver. (The plain rule, r = half the largest excess over the sum,
broke this both ways: a one-cell pit took half of each of its 8 donors' excess and became a spike; a cell with a
slightly lower and a much lower neighbour shed past the first.)

Why a settle terminates: every transfer t > 0 runs from a higher to a lower cell (d > thr >= 0) and the pair does
not cross, so it changes sum h^2 by t ((h'_n + h_n) - (h'_a + h_a)) < 0: the integer sum h^2 falls with every
sweep that moves soil, and no state repeats.

Neighbours are clamped to the active window: no flow crosses its border, which keeps a local step exact when
only the cells near the blade are swept. The blade's cells take part in no flow, and none crosses the border
of the load it carries (which loses soil past the blade's ends as particles instead).
"""

import functools
from types import SimpleNamespace

import taichi as ti

from . import runtime
from .types import BLADE, GRIDS, Counts, Spans, Stamps, Totals, Windows


@ti.func
def _clamped(i, j, i0, i1, j0, j1):
    """Neighbour rows and columns clamped into the window [i0, i1) x [j0, j1), and whether each is inside."""
    rows = ti.Vector([ti.max(i - 1, i0), i, ti.min(i + 1, i1 - 1)])
    cols = ti.Vector([ti.max(j - 1, j0), j, ti.min(j + 1, j1 - 1)])
    row_in = ti.Vector([i - 1 >= i0, True, i + 1 < i1])
    col_in = ti.Vector([j - 1 >= j0, True, j + 1 < j1])
    return rows, cols, row_in, col_in


@ti.func
def _interior(i, j):
    """The same for a cell whose 8 neighbours all lie in the window: no clamps and no flags, so that LLVM can
    fold them away and the loop over a row's interior is straight-line code."""
    return ti.Vector([i - 1, i, i + 1]), ti.Vector([j - 1, j, j + 1]), ti.Vector([True, True, True]), \
        ti.Vector([True, True, True])


SHARE_BITS = 15
"""Fixed-point bits of the receivers' shares: S = ONE takes every offer whole. 15 bits, so that floor(q S / ONE)
splits into int32 products that cannot overflow (``_apply``; int64 products are slower)."""
ONE = 1 << SHARE_BITS
SLACK_BITS = 15
"""The rates' numerator m is shrunk to m - (m >> SLACK_BITS) - 1 (``_shrunk``), in integers so that no float
reordering can undo it: then no rounding of the float operations (each within 2**-18 relative, approximate
division included) lifts an offer over its exact bound."""
RADIUS = 2
"""A cell's new height depends on the heights within RADIUS cells (its neighbours' rates and shares)."""
FAR = 2**30
"""A drop larger than any (the smallest drop of a cell with no receiver or no donor)."""


@ti.func
def _scale(offered, drop):
    """The share of ``offered`` quanta that moves at most cap = floor(drop / 2) of them, in ONE-ths: ONE, or
    floor(cap ONE / offered) exactly: a float quotient (integer division does not vectorize; it is within a
    unit) set right by integer checks either way."""
    cap = ti.cast(drop // 2, ti.i64) << SHARE_BITS
    over = ti.cast(ti.max(offered, 1), ti.i64)
    s = ti.cast(ti.min(ti.floor(ti.cast(cap, ti.f32) / ti.cast(over, ti.f32)), ONE), ti.i64)
    s += ti.select((s + 1) * over <= cap, 1, 0)
    s -= ti.select(s * over > cap, 1, 0)
    return ti.select(offered <= drop // 2, ONE, ti.cast(s, ti.i32))


@ti.func
def _shrunk(m):
    return m - (m >> SLACK_BITS) - 1


@ti.func
def _rate(src: ti.template(), wall: ti.template(), b, i, j, nb: ti.template(), thr_axis, thr_diag):
    """(r, S) of cell (i, j) with neighbours ``nb`` = (rows, cols, row_in, col_in): its rate as a donor and its
    share as a receiver. A pair is closed where the neighbour is outside the window, either cell is the blade,
    or only one is in the blade's load."""
    rows, cols, row_in, col_in = nb
    hc, wc = src[b, i, j], wall[b, i, j]
    largest = 0
    total = 0
    drop_out = FAR
    offered_in = 0
    drop_in = FAR
    for di, dj in ti.static(ti.ndrange(3, 3)):
        if ti.static(di != 1 or dj != 1):
            thr = thr_diag if ti.static(di != 1 and dj != 1) else thr_axis
            ni, nj = rows[di], cols[dj]
            d = hc - src[b, ni, nj]
            open_pair = row_in[di] & col_in[dj] & (wc == wall[b, ni, nj]) & (wc != BLADE)
            e_out = ti.select(open_pair, ti.max(d - thr, 0), 0)
            e_in = ti.select(open_pair, ti.max(-d - thr, 0), 0)
            largest = ti.max(largest, e_out)
            total += e_out
            drop_out = ti.min(drop_out, ti.select(e_out > 0, d, FAR))
            offered_in += e_in // 2
            drop_in = ti.min(drop_in, ti.select(e_in > 0, -d, FAR))
    r = ti.select(total > 0, 0.5 * _shrunk(ti.min(largest, drop_out)) / ti.max(total, 1), 0.0)
    return r, _scale(offered_in, drop_in)


@ti.func
def _apply(src: ti.template(), wall: ti.template(), rate: ti.template(), share: ti.template(), b, i, j,
           nb: ti.template(), thr_axis, thr_diag):
    """(new height, quanta out) of cell (i, j) with neighbours ``nb``: both sides of every pair evaluate
    floor(floor(e r of the giver) S of the taker / ONE), so each transfer is counted once on each side."""
    rows, cols, row_in, col_in = nb
    hc, wc, s_c = src[b, i, j], wall[b, i, j], share[b, i, j]
    delta = 0
    moved = 0
    for di, dj in ti.static(ti.ndrange(3, 3)):
        if ti.static(di != 1 or dj != 1):
            thr = thr_diag if ti.static(di != 1 and dj != 1) else thr_axis
            ni, nj = rows[di], cols[dj]
            d = hc - src[b, ni, nj]
            open_pair = row_in[di] & col_in[dj] & (wc == wall[b, ni, nj]) & (wc != BLADE)
            gives = d > 0
            r = ti.select(gives, rate[b, i, j], rate[b, ni, nj])
            q = ti.cast(ti.floor(ti.select(open_pair, ti.max(ti.abs(d) - thr, 0), 0) * r), ti.i32)
            s = ti.select(gives, share[b, ni, nj], s_c)
            t = (q >> SHARE_BITS) * s + (((q & (ONE - 1)) * s) >> SHARE_BITS)  # floor(q s / ONE), q's bits apart
            delta += ti.select(gives, -t, t)
            moved += ti.select(gives, t, 0)
    return hc + delta, moved


BAND_ROWS = 2
"""Activity bands: a sweep visits only the rows of the window with a change within a band of them in the previous
sweep, and in them only the columns within RADIUS of the bands' changes (``_awake_span``). The smallest height
that covers RADIUS: on an Init reset's settle, 43 % of the rows are awake on average against 71 % with bands of
8."""
ALL_AWAKE = -(2**31)
"""``since`` for the first sweep of a sequence: every cell of the window is visited."""
NO_CHANGE = (2**30, -(2**30))
"""The (first, last) changed column of a band that changed nothing."""


@ti.func
def _awake_span(stamp: ti.template(), spans: ti.template(), b, i, j0, jend, since):
    """[ja, je): the columns of row i to visit, within [j0, jend): every one when ``since`` is ALL_AWAKE; else those
    within RADIUS columns of a change that the band of row i or a neighbouring band made in the sweep numbered
    ``since`` (empty when they made none). ``spans[b, sweep & 1, band]`` holds a band's first and last changed
    column in the sweep numbered ``stamp[b, band]``.

    Why that suffices: a cell's new height depends on the heights within RADIUS = 2 cells of it (its neighbours'
    rates and shares depend on theirs), so a cell none of whose 2-neighbourhood changed in the last sweep changes
    no more in this one (its transfers are those of the last sweep, which left it as it was); bands are at least
    RADIUS rows high, so the band and its two neighbours hold that neighbourhood's rows. A stored rate or share of
    a cell not visited (1-neighbourhood) stays valid for the same reason, and a buffer of the ping-pong is not
    written where it already equals the other. So the visited cells give exactly the full sweep."""
    ja, je = j0, jend
    if since != ALL_AWAKE:
        lo, hi = NO_CHANGE
        for a in ti.static(range(-1, 2)):
            band = i // BAND_ROWS + a
            if 0 <= band < stamp.shape[1]:
                if stamp[b, band] >= since:
                    lo = ti.min(lo, spans[b, since & 1, band, 0])
                    hi = ti.max(hi, spans[b, since & 1, band, 1])
        ja, je = ti.max(j0, lo - RADIUS), ti.min(jend, hi + RADIUS + 1)
    return ja, je


assert BAND_ROWS >= RADIUS, "_awake_span's argument needs bands at least RADIUS rows high"


@ti.func
def _put_rate(src: ti.template(), wall: ti.template(), rate: ti.template(), share: ti.template(), b, i, j,
              nb: ti.template(), thr_axis, thr_diag):
    rate[b, i, j], share[b, i, j] = _rate(src, wall, b, i, j, nb, thr_axis, thr_diag)


@ti.func
def _put_height(src: ti.template(), dst: ti.template(), wall: ti.template(), rate: ti.template(),
                share: ti.template(), b, i, j, nb: ti.template(), thr_axis, thr_diag, lo, hi, out):
    """dst[b, i, j] = the cell's new height (``_apply``); returns the row's first and last changed column and its
    quanta out, updated with this cell's."""
    new, moved = _apply(src, wall, rate, share, b, i, j, nb, thr_axis, thr_diag)
    dst[b, i, j] = new
    changed = new != src[b, i, j]
    return ti.min(lo, ti.select(changed, j, NO_CHANGE[0])), ti.max(hi, ti.select(changed, j, NO_CHANGE[1])), \
        out + moved


@ti.func
def rates_pass(src: ti.template(), wall: ti.template(), win: ti.template(), wh, ww, thr_axis, thr_diag,
               rate: ti.template(), share: ti.template(), stamp: ti.template(), spans: ti.template(), since,
               sweep_id):
    """Pass 1: the rate and the share of every cell of each row's awake span (``_awake_span``) of each env's window.
    The window's first and last rows and each row's first and last cells take the clamped path; the rest of a span
    is a loop of its own, free of clamps and flags, which LLVM vectorizes. The same loop clears the spans that
    sweep ``sweep_id``'s apply pass records (row ii clears bands ii, ii + wh, ...), which this pass does not read
    (it reads those of sweep ``since``, the one before): a parallel loop of its own would cost a launch of the
    thread pool per sweep, more than the clearing."""
    ti.loop_config(serialize=runtime.serial)
    for b, ii in ti.ndrange(src.shape[0], wh):
        for k in range(ti.max(0, (stamp.shape[1] - ii + wh - 1) // wh)):
            spans[b, sweep_id & 1, ii + k * wh, 0], spans[b, sweep_id & 1, ii + k * wh, 1] = NO_CHANGE
        i0, i1, j0, j1 = win[b, 0], win[b, 1], win[b, 2], win[b, 3]
        i = i0 + ii
        jend = ti.min(j0 + ww, j1)
        if i < i1:
            ja, je = _awake_span(stamp, spans, b, i, j0, jend, since)
            if ja < je:
                if i - 1 >= i0 and i + 1 < i1 and jend - j0 >= 3:
                    if ja == j0:
                        _put_rate(src, wall, rate, share, b, i, j0, _clamped(i, j0, i0, i1, j0, j1), thr_axis,
                                  thr_diag)
                    for j in range(ti.max(ja, j0 + 1), ti.min(je, jend - 1)):
                        _put_rate(src, wall, rate, share, b, i, j, _interior(i, j), thr_axis, thr_diag)
                    if je == jend:
                        last = jend - 1
                        _put_rate(src, wall, rate, share, b, i, last, _clamped(i, last, i0, i1, j0, j1), thr_axis,
                                  thr_diag)
                else:
                    for j in range(ja, je):
                        _put_rate(src, wall, rate, share, b, i, j, _clamped(i, j, i0, i1, j0, j1), thr_axis,
                                  thr_diag)


@ti.func
def apply_pass(src: ti.template(), dst: ti.template(), wall: ti.template(), rate: ti.template(),
               share: ti.template(), win: ti.template(), wh, ww, thr_axis, thr_diag, moved: ti.template(), sweep,
               stamp: ti.template(), spans: ti.template(), since, sweep_id):
    """Pass 2: dst = src + inflows - outflows over each row's awake span (``_awake_span``) of each env's window;
    adds the quanta moved to moved[b, sweep], stamps the bands with a changed cell with ``sweep_id`` and records
    their first and last changed column in ``spans[b, sweep_id & 1]`` (cleared by ``rates_pass``)."""
    ti.loop_config(serialize=runtime.serial)
    for b, ii in ti.ndrange(src.shape[0], wh):
        i0, i1, j0, j1 = win[b, 0], win[b, 1], win[b, 2], win[b, 3]
        i = i0 + ii
        jend = ti.min(j0 + ww, j1)
        if i < i1:
            ja, je = _awake_span(stamp, spans, b, i, j0, jend, since)
            out_row = ti.i64(0)
            lo, hi = NO_CHANGE
            if ja < je:
                if i - 1 >= i0 and i + 1 < i1 and jend - j0 >= 3:
                    if ja == j0:
                        lo, hi, out_row = _put_height(src, dst, wall, rate, share, b, i, j0,
                                                      _clamped(i, j0, i0, i1, j0, j1), thr_axis, thr_diag, lo, hi,
                                                      out_row)
                    for j in range(ti.max(ja, j0 + 1), ti.min(je, jend - 1)):
                        lo, hi, out_row = _put_height(src, dst, wall, rate, share, b, i, j, _interior(i, j),
                                                      thr_axis, thr_diag, lo, hi, out_row)
                    if je == jend:
                        last = jend - 1
                        lo, hi, out_row = _put_height(src, dst, wall, rate, share, b, i, last,
                                                      _clamped(i, last, i0, i1, j0, j1), thr_axis, thr_diag, lo, hi,
                                                      out_row)
                else:
                    for j in range(ja, je):
                        lo, hi, out_row = _put_height(src, dst, wall, rate, share, b, i, j,
                                                      _clamped(i, j, i0, i1, j0, j1), thr_axis, thr_diag, lo, hi,
                                                      out_row)
            if lo <= hi:  # the band's rows may all write its stamp: the same value
                band = i // BAND_ROWS
                stamp[b, band] = sweep_id
                ti.atomic_min(spans[b, sweep_id & 1, band, 0], lo)
                ti.atomic_max(spans[b, sweep_id & 1, band, 1], hi)
            if out_row != 0:
                ti.atomic_add(moved[b, sweep], out_row)


@ti.func
def touch(stamp: ti.template(), spans: ti.template(), b, i, lo, hi, last_sweep):
    """Record a change of columns [lo, hi] of row i of env b made between two sweeps (by the blade or a parcel)
    as a change of the sweep numbered ``last_sweep``, so that the sweep that follows it visits their
    neighbourhood."""
    band = i // BAND_ROWS
    stamp[b, band] = last_sweep
    ti.atomic_min(spans[b, last_sweep & 1, band, 0], lo)
    ti.atomic_max(spans[b, last_sweep & 1, band, 1], hi)


@ti.func
def steep(h: ti.template(), b, i, j, thr_axis, thr_diag):
    """Whether cell (i, j) of env b stands more than the stable height difference above or below a neighbour. A
    change of a cell's mark (blade or load), which opens or closes its pairs, can change a flow only then: a pair
    within repose moves nothing, open or closed. So a mark changed at a cell that is not steep is no change for
    ``touch``; a height that changes later is touched where it changes."""
    hc = h[b, i, j]
    over = 0
    for di, dj in ti.static(ti.ndrange((-1, 2), (-1, 2))):
        if ti.static(di != 0 or dj != 0):
            thr = thr_diag if ti.static(di != 0 and dj != 0) else thr_axis
            ni, nj = i + di, j + dj
            if 0 <= ni < h.shape[1] and 0 <= nj < h.shape[2]:
                over += ti.select(ti.abs(hc - h[b, ni, nj]) > thr, 1, 0)
    return over > 0


@ti.func
def start_pass(h: ti.template(), scratch: ti.template(), win: ti.template(), wh, ww, thr_axis, thr_diag,
               stamp: ti.template(), spans: ti.template(), last_sweep):
    """A settle's start in place of a sweep of its whole window: each env's window of h copied into scratch (the
    sweeps' other buffer, which must equal the heights in the window), and every steep cell (``steep``) recorded
    as a change of sweep ``last_sweep`` (``touch``), one span a row. Only a steep cell has a pair out of repose,
    so only steep cells change in the sweep that follows, and it visits their neighbourhoods (``_awake_span``):
    the same sweep as one of the whole window. A rate or share left from before is read only on a pair within
    repose, where it multiplies zero."""
    ti.loop_config(serialize=runtime.serial)
    for b, ii in ti.ndrange(h.shape[0], wh):
        i, j0 = win[b, 0] + ii, win[b, 2]
        if i < win[b, 1]:
            lo, hi = _steep_span(h, scratch, b, i, j0, ti.min(j0 + ww, win[b, 3]), True, thr_axis, thr_diag,
                                 NO_CHANGE[0], NO_CHANGE[1])
            if lo <= hi:
                touch(stamp, spans, b, i, lo, hi, last_sweep)


@ti.func
def _steep_span(h: ti.template(), scratch: ti.template(), b, i, ja, je, copy: ti.template(), thr_axis, thr_diag, lo,
                hi):
    """Columns [ja, je) of row i of env b: their heights copied into ``scratch`` where ``copy``, and (lo, hi)
    widened to the steep ones among them (``steep``)."""
    for j in range(ja, je):
        if ti.static(copy):
            scratch[b, i, j] = h[b, i, j]
        if steep(h, b, i, j, thr_axis, thr_diag):
            lo, hi = ti.min(lo, j), ti.max(hi, j)
    return lo, hi


@ti.func
def _border_row(h: ti.template(), scratch: ti.template(), now: ti.template(), other: ti.template(), b, ii,
                entered: ti.template(), thr_axis, thr_diag, stamp: ti.template(), spans: ti.template(), last_sweep):
    """``border_pass`` on row ii of window ``now``: its cells outside window ``other``."""
    i = now[b, 0] + ii
    if i < now[b, 1]:
        j0, j1 = now[b, 2], now[b, 3]
        q0, q1 = other[b, 2], other[b, 3]
        if not (other[b, 0] <= i < other[b, 1]):
            q0, q1 = j1, j1  # the whole row
        lo, hi = NO_CHANGE
        for part in range(2):  # [j0, j1) less [q0, q1): the columns before q0, and after q1
            ja = ti.select(part == 0, j0, ti.max(j0, q1))
            je = ti.select(part == 0, ti.min(j1, q0), j1)
            lo, hi = _steep_span(h, scratch, b, i, ja, je, entered, thr_axis, thr_diag, lo, hi)
        if lo <= hi:
            touch(stamp, spans, b, i, lo, hi, last_sweep)


@ti.func
def border_pass(h: ti.template(), scratch: ti.template(), win: ti.template(), prev: ti.template(), wh, active,
                thr_axis, thr_diag, stamp: ti.template(), spans: ti.template(), last_sweep):
    """Where ``active``: the window moved from ``prev`` to ``win`` (both within ``wh`` rows) between two sweeps;
    the pairs of a cell that entered or left it opened or closed, which is a change (``touch``) only where that
    cell is steep (``steep``). A cell that entered gets its height in ``scratch`` too: the sweeps keep their other
    buffer equal to the heights only inside the window, and a sweep reads it wherever the sweep before did not
    write it."""
    ti.loop_config(serialize=runtime.serial)
    for b, ii in ti.ndrange(h.shape[0], wh):
        if active:
            _border_row(h, scratch, win, prev, b, ii, True, thr_axis, thr_diag, stamp, spans, last_sweep)
            _border_row(h, scratch, prev, win, b, ii, False, thr_axis, thr_diag, stamp, spans, last_sweep)


@ti.func
def fill_pass(mask: ti.template(), win: ti.template(), wh, value):
    """mask = value over each env's window (the rows within the extent ``wh``)."""
    ti.loop_config(serialize=runtime.serial)
    for b, ii in ti.ndrange(mask.shape[0], wh):
        i = win[b, 0] + ii
        j0, j1 = win[b, 2], win[b, 3]  # locals: a u8 store may alias the window's array for the compiler
        if i < win[b, 1]:
            for j in range(j0, j1):
                mask[b, i, j] = ti.cast(value, ti.u8)


@functools.cache
def build(storage: str) -> SimpleNamespace:
    """This module's kernels for the state arrays of ``storage`` ("ndarray" or "fields", see types.GRIDS)."""
    g = GRIDS[storage]

    @ti.kernel
    def slip_rates(src: g.i32, wall: g.u8, win: Windows, wh: ti.i32, ww: ti.i32, thr_axis: ti.i32, thr_diag: ti.i32,
                   rate: g.f32, share: g.i32, stamp: Stamps, spans: Spans, since: ti.i32, sweep_id: ti.i32):
        rates_pass(src, wall, win, wh, ww, thr_axis, thr_diag, rate, share, stamp, spans, since, sweep_id)

    @ti.kernel
    def slip_apply(src: g.i32, dst: g.i32, wall: g.u8, rate: g.f32, share: g.i32, win: Windows, wh: ti.i32,
                   ww: ti.i32, thr_axis: ti.i32, thr_diag: ti.i32, moved: Counts, sweep: ti.i32, stamp: Stamps,
                   spans: Spans, since: ti.i32, sweep_id: ti.i32):
        apply_pass(src, dst, wall, rate, share, win, wh, ww, thr_axis, thr_diag, moved, sweep, stamp, spans, since,
                   sweep_id)

    @ti.kernel
    def slip_pair(h: g.i32, scratch: g.i32, wall: g.u8, rate: g.f32, share: g.i32, win: Windows, wh: ti.i32,
                  ww: ti.i32, thr_axis: ti.i32, thr_diag: ti.i32, moved: Counts, first: ti.i32, stamp: Stamps,
                  spans: Spans, since: ti.i32, sweep_id: ti.i32):
        """Two sweeps in one launch, h -> scratch -> h, numbered sweep_id and sweep_id + 1; their transfers are
        counted in moved[b, first (+ 1)]. (More sweeps per kernel would save launches but Taichi's compile time
        grows steeply with kernel size.)"""
        rates_pass(h, wall, win, wh, ww, thr_axis, thr_diag, rate, share, stamp, spans, since, sweep_id)
        apply_pass(h, scratch, wall, rate, share, win, wh, ww, thr_axis, thr_diag, moved, first, stamp, spans, since,
                   sweep_id)
        rates_pass(scratch, wall, win, wh, ww, thr_axis, thr_diag, rate, share, stamp, spans, sweep_id, sweep_id + 1)
        apply_pass(scratch, h, wall, rate, share, win, wh, ww, thr_axis, thr_diag, moved, first + 1, stamp, spans,
                   sweep_id, sweep_id + 1)

    @ti.kernel
    def clear_counts(moved: Counts):
        """moved = 0: a settle's chunk counts its sweeps' transfers afresh."""
        ti.loop_config(serialize=runtime.serial)
        for b, k in ti.ndrange(moved.shape[0], moved.shape[1]):
            moved[b, k] = 0

    @ti.kernel
    def settle_start(h: g.i32, scratch: g.i32, win: Windows, wh: ti.i32, ww: ti.i32, thr_axis: ti.i32,
                     thr_diag: ti.i32, stamp: Stamps, spans: Spans, last_sweep: ti.i32):
        start_pass(h, scratch, win, wh, ww, thr_axis, thr_diag, stamp, spans, last_sweep)

    @ti.kernel
    def copy_window(src: g.i32, dst: g.i32, win: Windows, wh: ti.i32, ww: ti.i32):
        ti.loop_config(serialize=runtime.serial)
        for b, ii in ti.ndrange(src.shape[0], wh):
            i = win[b, 0] + ii
            if i < win[b, 1]:
                for jj in range(ww):
                    j = win[b, 2] + jj
                    if j < win[b, 3]:
                        dst[b, i, j] = src[b, i, j]

    @ti.kernel
    def abs_change(a: g.i32, b_: g.i32, win: Windows, wh: ti.i32, ww: ti.i32, out: Totals):
        """Sum of |a - b| over each env's window (twice the volume that changed place)."""
        ti.loop_config(serialize=runtime.serial)
        for b, ii in ti.ndrange(a.shape[0], wh):
            i = win[b, 0] + ii
            if i < win[b, 1]:
                row = ti.i64(0)
                for jj in range(ww):
                    j = win[b, 2] + jj
                    if j < win[b, 3]:
                        row += ti.abs(a[b, i, j] - b_[b, i, j])
                ti.atomic_add(out[b], row)

    return SimpleNamespace(
        slip_rates=slip_rates, slip_apply=slip_apply, slip_pair=slip_pair, clear_counts=clear_counts,
        settle_start=settle_start, copy_window=copy_window, abs_change=abs_change)


_ND = build("ndarray")
slip_rates = _ND.slip_rates
slip_apply = _ND.slip_apply
slip_pair = _ND.slip_pair
copy_window = _ND.copy_window
abs_change = _ND.abs_change
