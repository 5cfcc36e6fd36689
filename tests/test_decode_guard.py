"""A decoder that keeps failing is a driver failure: one traceback, a DriverError to the
supervisor, a restart with backoff, all counted; the live Hesai and Ouster drivers on loopback."""

from __future__ import annotations

import asyncio
import functools
import logging
import socket
from collections import Counter

import pytest

from drivers.hesai_xt32 import Xt32Driver, Xt32Options
from drivers.hesai_xt32.assembler import Xt32Decoder
from drivers.ouster import OusterDecoder, OusterDriver, OusterOptions
from edge.config import Mount, SensorSpec, SupervisorConfig
from edge.decode_guard import DecodeGuard
from edge.errors import DriverError
from edge.pcap import read_udp
from edge.supervisor import ChildState, Supervised, VirtualClock
from tests.conftest import free_udp_port
from tests.test_ouster_driver import OS1, recording

HESAI = "hesai/nebula_xt32_dual"


def wedge(*_args: object) -> list:
    raise RuntimeError("decoder wedged")


class Fatal:
    def __init__(self) -> None:
        self.errors: list[DriverError] = []

    def __call__(self, exc: DriverError) -> None:
        self.errors.append(exc)


def test_consecutive_exceptions_fail_once_and_a_good_decode_resets(caplog):
    counters: Counter[str] = Counter()
    guard = DecodeGuard("lidar", counters, max_consecutive=5)
    fatal = Fatal()
    guard.arm(fatal)
    with caplog.at_level(logging.WARNING, logger="edge.decode_guard"):
        for _ in range(4):
            assert guard.call(wedge) is None
        assert guard.call(lambda: [1]) == [1]  # a good decode: the streak starts again
        for _ in range(4):
            guard.call(wedge)
        assert not fatal.errors
        for _ in range(20):
            guard.call(wedge)
    assert len(fatal.errors) == 1  # handed over once per run
    assert "5 in a row" in str(fatal.errors[0])
    assert "decoder wedged" in str(fatal.errors[0])
    assert counters["decode_exceptions"] == 28
    assert counters["decode_failures"] == 1
    assert [r.exc_info is not None for r in caplog.records] == [True]  # the first one only
    guard.arm(fatal)  # the restarted run fails again, without another traceback
    for _ in range(5):
        guard.call(wedge)
    assert len(fatal.errors) == 2
    assert len(caplog.records) == 1


def test_a_rate_of_exceptions_fails_even_between_good_decodes():
    now = [0.0]
    counters: Counter[str] = Counter()
    guard = DecodeGuard("lidar", counters, max_consecutive=50, max_per_window=100,
                        window_s=10.0, monotonic=lambda: now[0])
    fatal = Fatal()
    guard.arm(fatal)
    for i in range(150):  # every other datagram fails, slowly: 50 in 10 s
        now[0] = i * 0.2
        guard.call(wedge if i % 3 == 0 else list)
    assert not fatal.errors
    for i in range(300):  # now fast: 100 in one window
        now[0] = 30.0 + i * 0.01
        guard.call(wedge if i % 2 else list)
    assert len(fatal.errors) == 1
    assert "in 10 s" in str(fatal.errors[0])


async def _send_until(payloads: list[bytes], port: int, done) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for _ in range(400):
            for i, p in enumerate(payloads):
                tx.sendto(p, ("127.0.0.1", port))
                if i % 20 == 19:
                    await asyncio.sleep(0.002)
                if done():
                    return


def _supervise_wedged(driver, payloads: list[bytes], port: int) -> Supervised:
    clock = VirtualClock()
    policy = SupervisorConfig(backoff_initial_s=0.5, backoff_max_s=4.0, stable_after_s=30.0,
                              max_restarts=100, restart_window_s=60.0)
    sup = Supervised(f"sensor:{driver.name}", functools.partial(driver.run, lambda m: None),
                     policy, monotonic=clock.monotonic, sleep=clock.sleep)

    async def main() -> None:
        task = asyncio.create_task(sup.run())
        await _send_until(payloads, port, lambda: sup.restarts >= 2)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(asyncio.wait_for(main(), 30))
    return sup


def _check(caplog, sup: Supervised, driver) -> None:
    assert sup.restarts >= 2, driver.counters
    assert sup.state is ChildState.STOPPED
    assert sup.last_error is not None
    assert sup.last_error.startswith("DriverError")
    assert "decoder keeps failing" in sup.last_error
    assert "decoder wedged" in sup.last_error
    c = driver.counters
    assert c["decode_exceptions"] >= 2 * 50
    assert c["decode_failures"] >= 2
    # One traceback of the decoder's exception in the whole journal, however many datagrams.
    wedged = [r for r in caplog.records if r.exc_info and isinstance(r.exc_info[1], RuntimeError)]
    assert len(wedged) == 1
    assert len(caplog.records) < 10, [r.getMessage() for r in caplog.records]


def test_wedged_hesai_decoder_restarts_the_live_driver(recordings, caplog, monkeypatch):
    payloads = [p.payload for p in read_udp(recordings / HESAI / "xt32_dual_4scans.pcap",
                                            dst_port=2368)][:400]
    monkeypatch.setattr(Xt32Decoder, "feed", wedge)
    port = free_udp_port()
    driver = Xt32Driver(SensorSpec("lidar_bow", "hesai_xt32", Mount(), Xt32Options(
        listen=f"127.0.0.1:{port}", gps_listen=None)))
    caplog.set_level(logging.INFO)
    sup = _supervise_wedged(driver, payloads, port)
    _check(caplog, sup, driver)
    assert "internal_errors" not in driver.counters


def test_wedged_ouster_decoder_restarts_the_live_driver(recordings, caplog, monkeypatch):
    payloads, _, _, meta = recording(recordings, OS1)
    monkeypatch.setattr(OusterDecoder, "feed", wedge)
    port = free_udp_port()
    driver = OusterDriver(SensorSpec("lidar_mast", "ouster", Mount(), OusterOptions(
        metadata=meta, lidar_listen=f"127.0.0.1:{port}", imu_listen=None)))
    caplog.set_level(logging.INFO)
    sup = _supervise_wedged(driver, payloads, port)
    _check(caplog, sup, driver)


def test_the_threshold_is_an_option():
    assert Xt32Options(max_decode_exceptions=3).max_decode_exceptions == 3
    driver = Xt32Driver(SensorSpec("l", "hesai_xt32", Mount(), Xt32Options(
        max_decode_exceptions=3)))
    assert driver.guard.max_consecutive == 3
    with pytest.raises(ValueError, match="greater than or equal to 1"):
        Xt32Options(max_decode_exceptions=0)
