"""Stereo pairing by time stamp: jitter, a frame lost on one side, clock offset, reordering."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from drivers.camera.pairing import StereoPairer, pair_times

MS = 1_000_000
PERIOD = 33 * MS  # ~30 fps
T0 = 1_700_000_000 * 1_000_000_000


def test_pair_times_with_jitter_and_a_lost_frame() -> None:
    rng = np.random.default_rng(1)
    base = T0 + np.arange(20) * PERIOD
    left = base + rng.integers(-2 * MS, 2 * MS, 20)
    right = np.delete(base + rng.integers(-2 * MS, 2 * MS, 20), 7)  # right lost frame 7
    il, ir = pair_times(left, right, 5 * MS)
    assert il.tolist() == [i for i in range(20) if i != 7]
    assert (left[il] - right[ir]).__abs__().max() <= 4 * MS
    # the right index skips nothing: right[7] is base[8]'s frame
    assert ir.tolist() == list(range(19))


def test_pair_times_skew_limit_and_empty_sides() -> None:
    il, ir = pair_times([0, 100, 200], [6, 103, 290], 5)
    assert (il.tolist(), ir.tolist()) == ([1], [1])  # 6 > 5 away; 290 far off
    assert len(pair_times([], [1, 2], 5)[0]) == 0
    assert len(pair_times([1, 2], [], 5)[1]) == 0


def test_pair_times_one_partner_for_two_neighbours() -> None:
    # a right frame between two left ones: only its nearest gets it
    il, ir = pair_times([0, 8], [5], 5)
    assert (il.tolist(), ir.tolist()) == ([1], [0])
    il, ir = pair_times([0, 10], [5], 5)  # a tie: the earlier
    assert (il.tolist(), ir.tolist()) == ([0], [0])


def stream(pairer: StereoPairer[str], events: list[tuple[str, int]]) -> list[tuple[str, str]]:
    out = []
    for side, t in events:
        for p in pairer.push(side, t, f"{side[0]}{t}"):  # type: ignore[arg-type]
            out.append((p.left.item, p.right.item))
    return out


def test_online_pairs_with_jitter_in_either_arrival_order() -> None:
    rng = np.random.default_rng(2)
    ev = []
    for k in range(30):
        tl = k * PERIOD + int(rng.integers(-3 * MS, 3 * MS))
        tr = k * PERIOD + int(rng.integers(-3 * MS, 3 * MS))
        ev += [("left", tl), ("right", tr)] if k % 2 else [("right", tr), ("left", tl)]
    p: StereoPairer[str] = StereoPairer(10 * MS)
    got = stream(p, ev)
    assert len(got) == 30
    assert p.counters["pairs"] == 30
    assert p.counters["unpaired_left"] == p.counters["unpaired_right"] == 0
    assert all(abs(s) <= 6 * MS for s in p.skews_ns)


def test_a_frame_lost_on_one_side_is_counted_and_the_rest_pair() -> None:
    c: Counter[str] = Counter()
    p: StereoPairer[str] = StereoPairer(5 * MS, counters=c)
    ev = []
    for k in range(20):
        ev.append(("left", k * PERIOD))
        if k != 5:
            ev.append(("right", k * PERIOD + MS))
    got = stream(p, ev)
    assert [g[0] for g in got] == [f"l{k * PERIOD}" for k in range(20) if k != 5]
    assert all(int(a[1:]) + MS == int(b[1:]) for a, b in got)
    assert c["unpaired_left"] == 1  # given up once the right side moved on
    assert c["unpaired_right"] == 0
    assert p.pending("left") == 0


def test_a_clock_offset_leaves_everything_unpaired_and_is_measured() -> None:
    p: StereoPairer[str] = StereoPairer(5 * MS)
    ev = []
    for k in range(30):
        ev += [("left", k * PERIOD), ("right", k * PERIOD + 12 * MS)]
    assert stream(p, ev) == []
    assert p.counters["unpaired_left"] > 20
    assert p.counters["unpaired_right"] > 20
    assert p.miss_offset_ms() == pytest.approx(12.0)
    # the same streams with the offset taken off the right times pair fully
    q: StereoPairer[str] = StereoPairer(5 * MS)
    fixed = [(s, t - 12 * MS if s == "right" else t) for s, t in ev]
    assert len(stream(q, fixed)) == 30


def test_out_of_order_arrivals_still_pair() -> None:
    p: StereoPairer[str] = StereoPairer(5 * MS)
    ev = [("left", 0), ("left", PERIOD), ("left", 2 * PERIOD),
          ("right", PERIOD), ("right", 0), ("right", 3 * PERIOD), ("right", 2 * PERIOD),
          ("left", 3 * PERIOD)]
    got = stream(p, ev)
    assert sorted(got) == sorted([(f"l{t}", f"r{t}") for t in (0, PERIOD, 2 * PERIOD,
                                                                3 * PERIOD)])
    assert got[0] == (f"l{PERIOD}", f"r{PERIOD}")  # handed out as it completed
    assert p.counters["unpaired_left"] == p.counters["unpaired_right"] == 0


def test_one_dead_side_is_bounded_by_the_buffer_depth() -> None:
    p: StereoPairer[str] = StereoPairer(5 * MS, depth=4)
    assert stream(p, [("left", k * PERIOD) for k in range(10)]) == []
    assert p.pending("left") == 4
    assert p.counters["unpaired_left"] == 6
    with pytest.raises(ValueError, match="side"):
        p.push("middle", 0, "x")  # type: ignore[arg-type]
