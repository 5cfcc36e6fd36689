"""Frame time stamps: hardware-trigger snapping, X-Timestamp headers, host fallback."""

from __future__ import annotations

import logging
from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from drivers.camera.options import CameraOptions, TriggerOptions
from drivers.camera.trigger import Stamper, TriggerClock, parse_stamp
from edge.messages import TimeQuality

NS = 1_000_000_000
MS = 1_000_000
SEC = 1_700_000_123 * NS  # a UTC second


def test_snaps_to_the_latest_trigger_before_receive_minus_latency() -> None:
    clk = TriggerClock(rate_hz=10, phase_ns=0, latency_ns=30 * MS, max_error_ns=5 * MS)
    # trigger at SEC + 300 ms, frame in 32 ms later (2 ms over the nominal latency)
    assert clk.snap(SEC + 332 * MS) == SEC + 300 * MS
    assert clk.snap(SEC + 330 * MS) == SEC + 300 * MS  # exactly the nominal latency
    assert clk.snap(SEC + 336 * MS) is None  # 6 ms late: over max_error
    assert clk.snap(SEC + 329 * MS) is None  # sooner than the latency: the 200 ms pulse
    assert clk.snap(SEC + 20 * MS) is None  # the latest pulse is the last second's 900 ms
    assert clk.snap(SEC + 31 * MS) == SEC  # the second's own pulse


def test_phase_and_a_rate_that_does_not_divide_the_second() -> None:
    clk = TriggerClock(rate_hz=7.5, phase_ns=50 * MS, latency_ns=0, max_error_ns=3 * MS)
    pulses = [SEC + 50 * MS + int(np.floor(k * NS / 7.5)) for k in range(8)]
    for p in pulses:
        assert clk.snap(p) == p
        assert clk.snap(p + 2 * MS) == p
    # the last pulse of the second is at +983.3 ms; the next second's first at +1050 ms
    assert clk.snap(SEC + 1049 * MS) is None
    assert clk.snap(SEC + NS + 50 * MS) == SEC + NS + 50 * MS
    inst, ok = clk.snap_many(np.array(pulses) + MS)
    assert inst.tolist() == pulses
    assert ok.all()


@settings(max_examples=300, deadline=None)
@given(rate=st.sampled_from([1.0, 5.0, 7.5, 10.0, 25.0, 29.97, 30.0, 60.0, 100.0]),
       phase=st.integers(0, NS - 1), latency=st.integers(0, 200 * MS),
       rx=st.integers(SEC, SEC + 10 * NS))
def test_the_snapped_instant_is_the_latest_pulse_at_or_before(
        rate: float, phase: int, latency: int, rx: int) -> None:
    clk = TriggerClock(rate, phase, latency, max_error_ns=NS // 2)
    inst, ok = clk.snap_many(np.array([rx]))
    t, x = int(inst[0]), rx - latency
    second = t - (t - phase) % NS  # the phased second the pulse belongs to
    pulses = [second + int(np.floor(k * NS / rate)) for k in range(int(np.ceil(rate)))
              if k < rate] + [second + NS]
    assert t in pulses
    nxt = pulses[pulses.index(t) + 1]
    assert t <= x < nxt
    assert bool(ok[0]) == (x - t <= NS // 2)
    assert clk.snap(rx) == (t if ok[0] else None)


def test_trigger_options_defaults_and_checks() -> None:
    t = TriggerOptions(rate_hz=20)
    assert t.max_error == pytest.approx(12.5)
    clk = TriggerClock.from_options(TriggerOptions(rate_hz=20, phase_s=0.01, latency_ms=8,
                                                   max_error_ms=4))
    assert (clk.phase_ns, clk.latency_ns, clk.max_error_ns) == (10 * MS, 8 * MS, 4 * MS)
    with pytest.raises(ValidationError, match="max_error_ms .* less than the trigger period"):
        TriggerOptions(rate_hz=20, max_error_ms=50)
    with pytest.raises(ValidationError, match="phase_s"):
        TriggerOptions(rate_hz=20, phase_s=1.5)


def test_stamper_trigger_falls_back_to_host_time_counts_and_warns_once(
        caplog: pytest.LogCaptureFixture) -> None:
    c: Counter[str] = Counter()
    o = CameraOptions(url="http://127.0.0.1:1/", timestamps="trigger",
                      trigger={"rate_hz": 10, "latency_ms": 30, "max_error_ms": 5})
    s = Stamper.from_options(o, c, "cam")
    assert s.stamp(SEC + 333 * MS) == (SEC + 300 * MS, TimeQuality.GNSS)
    with caplog.at_level(logging.WARNING, logger="drivers.camera"):
        # 50 ms late, and no frame came for the pulses between: nothing ties them to a pulse
        assert s.stamp(SEC + 580 * MS) == (SEC + 580 * MS, TimeQuality.HOST)
        assert s.stamp(SEC + 880 * MS) == (SEC + 880 * MS, TimeQuality.HOST)
    assert c["trigger_misses"] == 2
    (msg,) = [r.getMessage() for r in caplog.records]
    assert msg.startswith("cam: a frame came 50.0 ms after its latest trigger")


def test_stamper_header_and_host() -> None:
    c: Counter[str] = Counter()
    s = Stamper("header", counters=c)
    assert s.stamp(SEC, SEC - 40 * MS) == (SEC - 40 * MS, TimeQuality.SENSOR)
    assert s.stamp(SEC, None) == (SEC, TimeQuality.HOST)
    assert s.stamp(SEC, 5 * NS) == (SEC, TimeQuality.HOST)  # a camera clock at 1970
    assert (c["header_missing"], c["header_implausible"]) == (1, 1)
    assert Stamper("host").stamp(SEC, SEC - 1) == (SEC, TimeQuality.HOST)
    with pytest.raises(ValueError, match="TriggerClock"):
        Stamper("trigger")


def test_parse_stamp_reads_the_forms_servers_send() -> None:
    assert parse_stamp(b"1700000000123456789") == 1700000000123456789  # ns
    # mjpg-streamer's output_http and the ESP32 camera web server: "%d.%06d", s.us
    assert parse_stamp(b"1700000000.012345") == 1700000000012345000
    assert parse_stamp("1700000000.5") == 1700000000500000000
    assert parse_stamp("1700000000.1234567891") == 1700000000123456789  # past ns: cut
    assert parse_stamp("1700000000") == 1700000000 * NS  # integer seconds
    assert parse_stamp("1700000000123") == 1700000000123 * MS  # ms
    assert parse_stamp("1700000000123456") == 1700000000123456000  # us
    assert parse_stamp(" 42.000001 ") == 42 * NS + 1000  # a camera's seconds since boot
    for bad in (b"", b"-3", b"abc", b"1.", b".5", b"1e9", b"12.5.1", "１２".encode(),
                b"9" * 21, b"99999999999999999999", b"123456789012.5"):
        assert parse_stamp(bad) is None, bad


def test_timestamp_options_are_checked() -> None:
    with pytest.raises(ValidationError, match="needs a 'trigger' block"):
        CameraOptions(url="http://127.0.0.1:1/", timestamps="trigger")
    with pytest.raises(ValidationError, match="set timestamps: trigger"):
        CameraOptions(url="http://127.0.0.1:1/", trigger={"rate_hz": 10})
    with pytest.raises(ValidationError, match="X-Timestamp"):
        CameraOptions(device="/dev/video0", timestamps="header")
    with pytest.raises(ValidationError, match="right.url"):
        CameraOptions(url="http://127.0.0.1:1/", timestamps="header",
                      right={"device": "/dev/video1"})
