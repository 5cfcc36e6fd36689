"""Trigger labelling against synthetic receive times with load-like delays: frames delayed
past max_error (and past a whole period, in bursts) keep their own pulse when the sequence
tells which it is, are never labelled after their receive time, and never share a pulse."""

from __future__ import annotations

from collections import Counter

import numpy as np

from drivers.camera.trigger import Stamper, TriggerClock
from edge.messages import TimeQuality

NS = 1_000_000_000
MS = 1_000_000
SEC = 1_700_000_123 * NS
CLOCK = TriggerClock(rate_hz=10, phase_ns=0, latency_ns=30 * MS, max_error_ns=10 * MS)


def pulses(n: int, skip: tuple[int, ...] = ()) -> np.ndarray:
    return np.array([SEC + k * 100 * MS for k in range(n) if k not in skip], dtype=np.int64)


def load_delays(n: int, seed: int, late_share: float = 0.4, bursts: bool = False) -> np.ndarray:
    """Delay beyond latency of frames 100 ms apart: mostly within max_error, a share 10-80 ms
    late (a loaded host); ``bursts``: the reader stalls 100-260 ms (over a period) and then
    reads the frames that queued up meanwhile 1 ms apart. The order of arrival is kept."""
    rng = np.random.default_rng(seed)
    d = rng.uniform(0, 8, n)
    late = rng.random(n) < late_share
    d[late] = rng.uniform(10, 80, late.sum())
    if bursts:
        for start in rng.choice(np.arange(5, n - 10, 12), 6, replace=False):
            first = rng.uniform(100, 260)
            for i in range(4):
                d[start + i] = max(d[start + i], first + i - 100 * i)
    rx = np.arange(n) * 100.0 + d
    return ((np.maximum.accumulate(rx) - np.arange(n) * 100.0) * MS).astype(np.int64)


def run(stamper: Stamper, rx: np.ndarray, cam: np.ndarray | None = None
        ) -> list[tuple[int, TimeQuality]]:
    order = np.argsort(rx, kind="stable")  # frames come in the order they are received
    out: list[tuple[int, TimeQuality]] = [(0, TimeQuality.HOST)] * len(rx)
    for i in order:
        out[i] = stamper.stamp(int(rx[i]), None if cam is None else int(cam[i]))
    return out


def check_safe(got: list[tuple[int, TimeQuality]], rx: np.ndarray) -> list[int]:
    """No label after its receive time minus latency, no pulse twice; the labelled ones."""
    labelled = [t for t, q in got if q == TimeQuality.GNSS]
    assert len(labelled) == len(set(labelled)), "two frames on one pulse"
    for (t, q), r in zip(got, rx.tolist(), strict=True):
        if q == TimeQuality.GNSS:
            assert t <= r - CLOCK.latency_ns
    return labelled


def test_frames_late_by_load_keep_their_pulse_without_a_camera_time() -> None:
    truth = pulses(300)
    rx = truth + CLOCK.latency_ns + load_delays(300, seed=1)
    c: Counter[str] = Counter()
    got = run(Stamper("trigger", CLOCK, c), rx)
    check_safe(got, rx)
    for (t, q), p in zip(got, truth.tolist(), strict=True):
        assert q != TimeQuality.GNSS or t == p
    assert c["trigger_late"] > 60  # about 40 % came past max_error ...
    assert c["trigger_misses"] <= 3  # ... and are labelled all the same


def test_bursts_over_a_period_are_counted_never_silently_shifted() -> None:
    truth = pulses(300)
    rx = truth + CLOCK.latency_ns + load_delays(300, seed=2, bursts=True)
    c: Counter[str] = Counter()
    got = run(Stamper("trigger", CLOCK, c), rx)
    labelled = check_safe(got, rx)
    wrong = sum(q == TimeQuality.GNSS and t != p for (t, q), p in zip(got, truth.tolist(),
                                                                      strict=True))
    # a frame a period late looks like the next pulse's; its successor then finds its pulse
    # taken and is counted, so every wrong label comes with a counted repeat
    assert wrong <= c["trigger_repeats"]
    assert c["trigger_repeats"] >= 1
    assert len(labelled) >= 270


def test_a_camera_clock_of_its_own_counts_pulses_through_any_delay() -> None:
    truth = pulses(300, skip=(40, 41, 90, 200))  # frames the camera or the network lost
    rx = truth + CLOCK.latency_ns + load_delays(len(truth), seed=3, bursts=True)
    cam = truth - SEC + 12_345 * NS + 7 * MS  # seconds since the camera booted
    cam[150:] += 3 * NS // 10**5  # 30 us of jitter is nothing on a 100 ms grid
    c: Counter[str] = Counter()
    got = run(Stamper("trigger", CLOCK, c), rx, cam)
    check_safe(got, rx)
    assert [t for t, _ in got] == truth.tolist()
    assert all(q == TimeQuality.GNSS for _, q in got)
    assert c["trigger_misses"] == 0


def test_a_utc_camera_time_names_its_pulse() -> None:
    truth = pulses(50)
    rx = truth + CLOCK.latency_ns + np.linspace(150, 400, 50).astype(np.int64) * MS
    got = run(Stamper("trigger", CLOCK), rx, truth + 2 * MS)  # stamped 2 ms after the pulse
    assert got == [(p, TimeQuality.GNSS) for p in truth.tolist()]


def test_a_wrong_rate_or_latency_is_missed_not_labelled() -> None:
    frames = SEC + np.arange(200, dtype=np.int64) * 50 * MS  # 20 Hz on a 10 Hz trigger
    rx = frames + CLOCK.latency_ns + 2 * MS
    for cam in (None, frames - SEC):
        c: Counter[str] = Counter()
        got = run(Stamper("trigger", CLOCK, c), rx, cam)
        check_safe(got, rx)
        assert c["trigger_repeats"] >= 95  # every other frame comes for a pulse already taken
        assert all(t % (100 * MS) == 0 for t, q in got if q == TimeQuality.GNSS)
    truth = pulses(100)
    rx = truth + CLOCK.latency_ns + 45 * MS  # every frame 45 ms later than configured
    for cam in (None, truth - SEC + 5 * NS):
        c = Counter()
        got = run(Stamper("trigger", CLOCK, c), rx, cam)
        assert all(q == TimeQuality.HOST for _, q in got)
        assert c["trigger_misses"] == 100


def test_stereo_sides_have_their_own_sequences() -> None:
    c: Counter[str] = Counter()
    s = Stamper("trigger", CLOCK, c)
    for k in range(20):
        rx = SEC + k * 100 * MS + 32 * MS
        assert s.stamp(rx, None, "left") == (SEC + k * 100 * MS, TimeQuality.GNSS)
        assert s.stamp(rx + MS, None, "right") == (SEC + k * 100 * MS, TimeQuality.GNSS)
    assert c["trigger_misses"] == 0
