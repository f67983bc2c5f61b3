"""8-neighbour angle-of-repose slippage, Jacobi style, in three passes over a snapshot; monotone, exact in quanta.

The excess of cell a over neighbour n is ``e_an = h_a - h_n - thr`` (thr the stable height difference at the
neighbour's distance: dx along axes, sqrt(2) dx along diagonals) and its drop ``d_an = h_a - h_n``.

1. Rates: each cell gets ``r_a = (max_n e_an / 2) / sum_n e_an`` over its neighbours with e_an > 0: it offers
   half of its largest excess, shared in proportion to the excesses (thermal-erosion relaxation), so a tall
   column falls in a few sweeps. The offer along a pair is ``q_an = floor(e_an * r_a)`` whole quanta.
2. Shares: each cell c caps what it gives and what it takes to half of its smallest drop along a pair that
   offers anything: ``cap_out = floor(min d_cn / 2)`` over its receivers (q_cn > 0), ``cap_in =
   floor(min d_ac / 2)`` over its donors (q_ac > 0), and stores the integer scales ``S = ONE`` where the offers'
   sum Q is within the cap, else ``floor(cap * ONE / Q)`` (both packed in one int32, ``ONE = 2**SHARE_BITS``).
3. Apply: the pair moves ``t_an = floor(q_an * min(S_out_a, S_in_n) / ONE)``; each cell gathers its inflows
   and outflows from that same integer expression, so no atomics are needed, mass is exact, and the result
   does not depend on the order of cells or threads. Where no cap binds, t_an = q_an (the plain rule).

Why it is monotone (no cell passes a cell it traded with): sum_n t_an <= floor(S_out_a sum_n q_an / ONE) <=
cap_out_a and likewise sum_a t_an <= cap_in_n (floors only lower, min only lowers). If t_an > 0 then q_an > 0,
so n is among a's receivers and a among n's donors: the outflow of a and the inflow of n are each at most
d_an / 2. Hence h'_a - h'_n = d_an - out_a - in_n + in_a + out_n >= 0: the donor ends no lower than the
receiver. (The plain rule breaks this both ways: a pit with 8 donors takes half of each one's excess and
becomes a spike; a cell with one slightly lower and one much lower neighbour sheds past the first.)

Why a settle terminates: every transfer t > 0 runs from a higher to a lower cell (d > thr >= 0) and the pair does
not cross, so each changes sum h^2 by t ((h'_n + h_n) - (h'_a + h_a)) < 0: the integer sum h^2 falls with every
sweep that moves soil, and no state repeats.

Neighbours are clamped to the active window: no flow crosses its border, which keeps a local step exact when
only the cells near the blade are swept. The blade's cells take part in no flow, and none crosses the border
of the load it carries (which loses soil past the blade's ends as particles instead).
"""

import functools
from types import SimpleNamespace

import taichi as ti

from .types import BLADE, GRIDS, Counts, Stamps, Totals, Windows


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


SHARE_BITS = 14
"""Fixed-point bits of the shares: ONE = 2**14 means no scaling; two shares fit in an int32's 16-bit halves."""
ONE = 1 << SHARE_BITS
LOW = (1 << 16) - 1
RADIUS = 3
"""A cell's new height depends on the heights within RADIUS cells: its neighbours' shares read their
neighbours' rates, which read theirs."""
FAR = 2**30
"""A drop larger than any (the smallest drop of a cell that trades with nobody)."""


@ti.func
def _excess(src: ti.template(), wall: ti.template(), b, hc, wc, ni, nj, thr, inside):
    """e_an of the centre (height hc, mask wc) over neighbour (ni, nj); 0 where the neighbour is outside the
    window, either cell is the blade, only one is in the blade's load, or the slope is stable."""
    open_pair = inside & (wc == wall[b, ni, nj]) & (wc != BLADE)
    return ti.select(open_pair, ti.max(hc - src[b, ni, nj] - thr, 0), 0)


@ti.func
def _offers(src: ti.template(), wall: ti.template(), rate: ti.template(), b, i, j, ni, nj, thr, inside):
    """(q out, q in, drop) of cell (i, j) with neighbour (ni, nj): the offers floor(e * r) of each side to the
    other (at most one is nonzero) and h_c - h_n. The one expression both sides of a pair evaluate."""
    hc, wc, hn = src[b, i, j], wall[b, i, j], src[b, ni, nj]
    open_pair = inside & (wc == wall[b, ni, nj]) & (wc != BLADE)
    d = hc - hn
    q_out = ti.cast(ti.floor(ti.select(open_pair, ti.max(d - thr, 0), 0) * rate[b, i, j]), ti.i32)
    q_in = ti.cast(ti.floor(ti.select(open_pair, ti.max(-d - thr, 0), 0) * rate[b, ni, nj]), ti.i32)
    return q_out, q_in, d


@ti.func
def _rate(src: ti.template(), wall: ti.template(), rate: ti.template(), b, i, j, nb: ti.template(), thr_axis,
          thr_diag):
    """r_a of cell (i, j) with neighbours ``nb`` = (rows, cols, row_in, col_in) (``rate`` is not read)."""
    rows, cols, row_in, col_in = nb
    hc, wc = src[b, i, j], wall[b, i, j]
    largest = 0
    total = 0
    for di, dj in ti.static(ti.ndrange(3, 3)):
        if ti.static(di != 1 or dj != 1):
            thr = thr_diag if ti.static(di != 1 and dj != 1) else thr_axis
            e = _excess(src, wall, b, hc, wc, rows[di], cols[dj], thr, row_in[di] & col_in[dj])
            largest = ti.max(largest, e)
            total += e
    return ti.select(total > 0, 0.5 * largest / ti.max(total, 1), 0.0)


@ti.func
def _scale(offered, drop):
    """The share of ``offered`` quanta that moves at most floor(drop / 2) of them, in ONE-ths."""
    cap = ti.cast(drop // 2, ti.i64)
    return ti.select(offered <= cap, ONE, ti.cast((cap << SHARE_BITS) // ti.max(offered, 1), ti.i32))


@ti.func
def _share(src: ti.template(), wall: ti.template(), rate: ti.template(), b, i, j, nb: ti.template(), thr_axis,
           thr_diag):
    """S_out | S_in << 16 of cell (i, j) with neighbours ``nb``: the scales of its offers out and in that keep
    each within half of its smallest drop along a pair that offers."""
    rows, cols, row_in, col_in = nb
    offered_out = 0
    offered_in = 0
    drop_out = FAR
    drop_in = FAR
    for di, dj in ti.static(ti.ndrange(3, 3)):
        if ti.static(di != 1 or dj != 1):
            thr = thr_diag if ti.static(di != 1 and dj != 1) else thr_axis
            q_out, q_in, d = _offers(src, wall, rate, b, i, j, rows[di], cols[dj], thr, row_in[di] & col_in[dj])
            offered_out += q_out
            offered_in += q_in
            drop_out = ti.select(q_out > 0, ti.min(drop_out, d), drop_out)
            drop_in = ti.select(q_in > 0, ti.min(drop_in, -d), drop_in)
    return _scale(offered_out, drop_out) | (_scale(offered_in, drop_in) << 16)


@ti.func
def _apply(src: ti.template(), wall: ti.template(), rate: ti.template(), share: ti.template(), b, i, j,
           nb: ti.template(), thr_axis, thr_diag):
    """(new height, quanta out) of cell (i, j) with neighbours ``nb``: both sides of every pair evaluate
    floor(q * min(S_out of the giver, S_in of the taker) / ONE), so each transfer is counted once on each side."""
    rows, cols, row_in, col_in = nb
    s_c = share[b, i, j]
    out_c, in_c = s_c & LOW, s_c >> 16
    delta = 0
    moved = 0
    for di, dj in ti.static(ti.ndrange(3, 3)):
        if ti.static(di != 1 or dj != 1):
            thr = thr_diag if ti.static(di != 1 and dj != 1) else thr_axis
            ni, nj = rows[di], cols[dj]
            q_out, q_in, _ = _offers(src, wall, rate, b, i, j, ni, nj, thr, row_in[di] & col_in[dj])
            s_n = share[b, ni, nj]
            o = ti.cast((ti.cast(q_out, ti.i64) * ti.min(out_c, s_n >> 16)) >> SHARE_BITS, ti.i32)
            inflow = ti.cast((ti.cast(q_in, ti.i64) * ti.min(s_n & LOW, in_c)) >> SHARE_BITS, ti.i32)
            delta += inflow - o
            moved += o
    return src[b, i, j] + delta, moved


BAND_ROWS = 8
"""Activity bands: a sweep visits only the rows of the window with a change within a band of them in the previous
sweep."""
ALL_AWAKE = -(2**31)
"""``since`` for the first sweep of a sequence: every row of the window is visited."""


@ti.func
def _awake(stamp: ti.template(), b, band, since):
    """Whether band ``band`` or a neighbouring one changed in a sweep numbered ``since`` or later.

    Why that suffices: a cell's new height depends on the heights within RADIUS = 3 cells of it (its neighbours'
    shares read their neighbours' rates, which read theirs), so a cell none of whose 3-neighbourhood changed in
    the last sweep changes no more in this one (its transfers are those of the last sweep, which left it as it
    was); bands are at least 3 rows high, so the band and its two neighbours hold that neighbourhood. A stored
    rate (1-neighbourhood) or share (2-neighbourhood) of a row not visited stays valid for the same reason, and a
    buffer of the ping-pong is not written where it already equals the other. So the visited rows give exactly
    the full sweep."""
    awake = False
    for a in ti.static(range(-1, 2)):
        if 0 <= band + a < stamp.shape[1]:
            if stamp[b, band + a] >= since:
                awake = True
    return awake


assert BAND_ROWS >= RADIUS, "_awake's argument needs bands at least RADIUS rows high"


@ti.func
def _cell_pass(src: ti.template(), wall: ti.template(), rate: ti.template(), win: ti.template(), wh, ww, thr_axis,
               thr_diag, out: ti.template(), stamp: ti.template(), since, cell: ti.template()):
    """out = cell(...) for every cell of the awake rows (``_awake``) of each env's window. The window's first and
    last rows and each row's first and last cells take the clamped path; the interior of a row is a loop of its
    own, free of clamps and flags, which LLVM vectorizes (why activity goes by whole rows)."""
    for b, ii in ti.ndrange(src.shape[0], wh):
        i0, i1, j0, j1 = win[b, 0], win[b, 1], win[b, 2], win[b, 3]
        i = i0 + ii
        if i < i1 and _awake(stamp, b, i // BAND_ROWS, since):
            jend = ti.min(j0 + ww, j1)
            if i - 1 >= i0 and i + 1 < i1 and jend - j0 >= 3:
                out[b, i, j0] = cell(src, wall, rate, b, i, j0, _clamped(i, j0, i0, i1, j0, j1), thr_axis, thr_diag)
                for j in range(j0 + 1, jend - 1):
                    out[b, i, j] = cell(src, wall, rate, b, i, j, _interior(i, j), thr_axis, thr_diag)
                last = jend - 1
                out[b, i, last] = cell(src, wall, rate, b, i, last, _clamped(i, last, i0, i1, j0, j1), thr_axis,
                                       thr_diag)
            else:
                for j in range(j0, jend):
                    out[b, i, j] = cell(src, wall, rate, b, i, j, _clamped(i, j, i0, i1, j0, j1), thr_axis, thr_diag)


@ti.func
def rates_pass(src: ti.template(), wall: ti.template(), win: ti.template(), wh, ww, thr_axis, thr_diag,
               rate: ti.template(), share: ti.template(), stamp: ti.template(), since):
    """Passes 1 and 2: the rate r_a, then the shares, of every cell of the awake rows of each env's window."""
    _cell_pass(src, wall, rate, win, wh, ww, thr_axis, thr_diag, rate, stamp, since, _rate)
    _cell_pass(src, wall, rate, win, wh, ww, thr_axis, thr_diag, share, stamp, since, _share)


@ti.func
def apply_pass(src: ti.template(), dst: ti.template(), wall: ti.template(), rate: ti.template(),
               share: ti.template(), win: ti.template(), wh, ww, thr_axis, thr_diag, moved: ti.template(), sweep,
               stamp: ti.template(), since, sweep_id):
    """Pass 3: dst = src + inflows - outflows over the awake rows of each env's window; adds the quanta moved to
    moved[b, sweep] and stamps the bands with a changed cell with ``sweep_id``."""
    for b, ii in ti.ndrange(src.shape[0], wh):
        i0, i1, j0, j1 = win[b, 0], win[b, 1], win[b, 2], win[b, 3]
        i = i0 + ii
        if i < i1 and _awake(stamp, b, i // BAND_ROWS, since):
            jend = ti.min(j0 + ww, j1)
            out_row = ti.i64(0)
            churn = 0  # the bits of every cell's change: 0 when none changed
            if i - 1 >= i0 and i + 1 < i1 and jend - j0 >= 3:
                first, o = _apply(src, wall, rate, share, b, i, j0, _clamped(i, j0, i0, i1, j0, j1), thr_axis,
                                  thr_diag)
                dst[b, i, j0] = first
                churn |= first - src[b, i, j0]
                out_row += o
                for j in range(j0 + 1, jend - 1):
                    mid, o2 = _apply(src, wall, rate, share, b, i, j, _interior(i, j), thr_axis, thr_diag)
                    dst[b, i, j] = mid
                    churn |= mid - src[b, i, j]
                    out_row += o2
                last = jend - 1
                end, o3 = _apply(src, wall, rate, share, b, i, last, _clamped(i, last, i0, i1, j0, j1), thr_axis,
                                 thr_diag)
                dst[b, i, last] = end
                churn |= end - src[b, i, last]
                out_row += o3
            else:
                for j in range(j0, jend):
                    edge, o4 = _apply(src, wall, rate, share, b, i, j, _clamped(i, j, i0, i1, j0, j1), thr_axis,
                                      thr_diag)
                    dst[b, i, j] = edge
                    churn |= edge - src[b, i, j]
                    out_row += o4
            if churn != 0:  # the band's rows may all write it: the same value
                stamp[b, i // BAND_ROWS] = sweep_id
            if out_row != 0:
                ti.atomic_add(moved[b, sweep], out_row)


@ti.func
def fill_pass(mask: ti.template(), win: ti.template(), wh, ww, value):
    for b, ii in ti.ndrange(mask.shape[0], wh):
        i = win[b, 0] + ii
        if i < win[b, 1]:
            for jj in range(ww):
                j = win[b, 2] + jj
                if j < win[b, 3]:
                    mask[b, i, j] = ti.cast(value, ti.u8)


@functools.cache
def build(storage: str) -> SimpleNamespace:
    """This module's kernels for the state arrays of ``storage`` ("ndarray" or "fields", see types.GRIDS)."""
    g = GRIDS[storage]

    @ti.kernel
    def slip_rates(src: g.i32, wall: g.u8, win: Windows, wh: ti.i32, ww: ti.i32, thr_axis: ti.i32,
                   thr_diag: ti.i32, rate: g.f32, share: g.i32, stamp: Stamps, since: ti.i32):
        """Passes 1 and 2 (rates and shares)."""
        rates_pass(src, wall, win, wh, ww, thr_axis, thr_diag, rate, share, stamp, since)

    @ti.kernel
    def slip_apply(src: g.i32, dst: g.i32, wall: g.u8, rate: g.f32, share: g.i32, win: Windows, wh: ti.i32,
                   ww: ti.i32, thr_axis: ti.i32, thr_diag: ti.i32, moved: Counts, sweep: ti.i32, stamp: Stamps,
                   since: ti.i32, sweep_id: ti.i32):
        apply_pass(src, dst, wall, rate, share, win, wh, ww, thr_axis, thr_diag, moved, sweep, stamp, since,
                   sweep_id)

    @ti.kernel
    def slip_pair(h: g.i32, scratch: g.i32, wall: g.u8, rate: g.f32, share: g.i32, win: Windows, wh: ti.i32,
                  ww: ti.i32, thr_axis: ti.i32, thr_diag: ti.i32, moved: Counts, first: ti.i32, stamp: Stamps,
                  since: ti.i32, sweep_id: ti.i32):
        """Two sweeps in one launch, h -> scratch -> h, numbered sweep_id and sweep_id + 1; their transfers are
        counted in moved[b, first (+ 1)]. (More sweeps per kernel would save launches but Taichi's compile time
        grows steeply with kernel size.)"""
        rates_pass(h, wall, win, wh, ww, thr_axis, thr_diag, rate, share, stamp, since)
        apply_pass(h, scratch, wall, rate, share, win, wh, ww, thr_axis, thr_diag, moved, first, stamp, since,
                   sweep_id)
        rates_pass(scratch, wall, win, wh, ww, thr_axis, thr_diag, rate, share, stamp, sweep_id)
        apply_pass(scratch, h, wall, rate, share, win, wh, ww, thr_axis, thr_diag, moved, first + 1, stamp,
                   sweep_id, sweep_id + 1)

    @ti.kernel
    def copy_window(src: g.i32, dst: g.i32, win: Windows, wh: ti.i32, ww: ti.i32):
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
        slip_rates=slip_rates, slip_apply=slip_apply, slip_pair=slip_pair, copy_window=copy_window,
        abs_change=abs_change)


_ND = build("ndarray")
slip_rates = _ND.slip_rates
slip_apply = _ND.slip_apply
slip_pair = _ND.slip_pair
copy_window = _ND.copy_window
abs_change = _ND.abs_change
