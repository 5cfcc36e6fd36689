"""Hesai PTC: the client's framing and errors against a scripted server, then against the
simulated XT32's PTC server: calibration, config, status, a switch to dual return seen as
500-packet rotations by the driver, standby, and the settings push tool."""

from __future__ import annotations

import asyncio
import struct
import sys
from collections.abc import Awaitable, Callable
from pathlib import Path

import numpy as np
import pytest
import yaml

from drivers.hesai_xt32 import PtcClient, Xt32Decoder, Xt32Driver, Xt32Options
from drivers.hesai_xt32.calibration import Xt32Calibration, parse_angles
from drivers.hesai_xt32.ptc import (
    PtcCommandError,
    PtcConfig,
    PtcConnectError,
    PtcProtocolError,
    encode_frame,
    read_sensor_info,
)
from edge.config import Mount, SensorSpec
from firmware_configs.hesai_xt32.push import load_settings, push
from simulators.clock import SimClock
from simulators.device import SimDeviceSpec
from simulators.hesai_xt32 import HesaiXt32Sim, Xt32SimOptions
from simulators.runner import parse_scenario
from simulators.world import World
from tests.conftest import free_udp_port

REPO = Path(__file__).resolve().parents[1]
CALIB = Path("hesai/nebula_xt32_dual/PandarXT32.csv")


async def until(pred: Callable[[], bool], timeout: float = 15.0) -> None:
    for _ in range(int(timeout / 0.01)):
        if pred():
            return
        await asyncio.sleep(0.01)
    raise AssertionError("condition not reached in time")


# -- the client against a scripted server -------------------------------------------------

async def scripted(reply: Callable[[bytes], bytes | None],
                   body: Callable[[PtcClient, list[bytes]], Awaitable[None]],
                   timeout_s: float = 2.0) -> list[bytes]:
    """Run ``body`` with a client connected to a server answering each request with
    ``reply(request)`` (None: say nothing; the connection closes after the reply)."""
    seen: list[bytes] = []

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        head = await reader.readexactly(8)
        req = head + await reader.readexactly(struct.unpack(">I", head[4:])[0])
        seen.append(req)
        out = reply(req)
        if out is None:
            await asyncio.sleep(5)
        else:
            writer.write(out)
            await writer.drain()
        writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    try:
        async with PtcClient("127.0.0.1", port, timeout_s) as ptc:
            await body(ptc, seen)
    finally:
        server.close()
    return seen


def test_request_framing_and_reply_payload() -> None:
    async def body(ptc: PtcClient, seen: list[bytes]) -> None:
        assert await ptc.request(0x18, b"\x01\x00\x5a") == b"pong"

    seen = asyncio.run(scripted(lambda req: encode_frame(req[2], b"pong"), body))
    assert seen == [b"\x47\x74\x18\x00\x00\x00\x00\x03\x01\x00\x5a"]
    assert encode_frame(0x05) == bytes.fromhex("4774050000000000")


@pytest.mark.parametrize(("reply", "error", "match"), [
    (lambda req: encode_frame(req[2], b"", code=5), PtcCommandError, "0x05 .server does not support"),
    (lambda req: b"\x47\x74\x09", PtcProtocolError, "short reply.*3 of 8"),
    (lambda req: encode_frame(req[2], b"0123456789")[:12], PtcProtocolError, "4 of 10 payload"),
    (lambda req: b"HTTP/1.1" + bytes(8), PtcProtocolError, "0x4774"),
    (lambda req: encode_frame(0x07, b""), PtcProtocolError, "reply to 0x07 for request 0x09"),
    (lambda req: None, PtcProtocolError, "no complete reply"),
    (lambda req: encode_frame(req[2], bytes(20)), PtcProtocolError, "short get_lidar_status"),
])
def test_clear_errors(reply: Callable[[bytes], bytes | None], error: type, match: str) -> None:
    async def body(ptc: PtcClient, seen: list[bytes]) -> None:
        with pytest.raises(error, match=match):
            await ptc.get_status()

    asyncio.run(scripted(reply, body, timeout_s=0.3))


def test_command_error_names_the_command_and_code() -> None:
    err = PtcCommandError(0x1E, 1)
    assert (err.cmd, err.code) == (0x1E, 1)
    assert "set_return_mode" in str(err)
    assert "invalid input parameter" in str(err)


def test_connect_failure_and_read_sensor_info_never_raises() -> None:
    port = free_udp_port()  # nothing listens on this TCP port either, in all likelihood

    async def main() -> None:
        with pytest.raises(PtcConnectError):
            await PtcClient("127.0.0.1", port, 1.0).connect()
        info = await read_sensor_info("127.0.0.1", port, 1.0)
        assert info.config is None
        assert "connect" in info.errors

    asyncio.run(main())


def test_config_reply_layout() -> None:
    raw = (bytes([192, 168, 1, 201]) + bytes([255, 255, 255, 0]) + bytes([192, 168, 1, 1])
           + bytes([255, 255, 255, 255])
           + struct.pack(">HHHBHHHBBBBBBBH", 2368, 10110, 1200, 1, 90, 0, 3600, 1, 1, 0, 2, 0,
                         0, 0, 0) + bytes([3, 1, 0]) + bytes(6))
    cfg = PtcConfig.from_bytes(raw)
    assert (cfg.ipaddr, cfg.dest_ipaddr) == ("192.168.1.201", "255.255.255.255")
    assert (cfg.dest_lidar_udp_port, cfg.dest_gps_udp_port, cfg.spin_rate) == (2368, 10110, 1200)
    assert (cfg.sync, cfg.sync_angle, cfg.clock_source) == (True, 90, "ptp")
    assert (cfg.return_mode, cfg.standby_mode, cfg.clock_data_fmt) == ("last_strongest", False, 3)
    with pytest.raises(PtcProtocolError, match="short get_config_info"):
        PtcConfig.from_bytes(raw[:37])


# -- against the simulated sensor ---------------------------------------------------------

def make_sim(lidar_port: int, gps_port: int, speed: float = 0, **opts: object) -> HesaiXt32Sim:
    clock = SimClock(None, speed=speed)  # 0: as fast as possible, from now
    data = {"origin": {"lat": 63.44, "lon": 10.4}, "spray": {"points_per_frame": 0},
            "water": {"return_probability": 0.0},
            "targets": [{"id": "s", "class": "ship", "position": {"north": 40, "east": 0}}]}
    spec = SimDeviceSpec("lidar", "hesai_xt32", Mount(), f"127.0.0.1:{lidar_port}",
                         Xt32SimOptions(gps_target=f"127.0.0.1:{gps_port}", **opts))
    return HesaiXt32Sim(spec, World(parse_scenario(data), clock.start_ns), clock)


async def started(dev: HesaiXt32Sim) -> tuple[asyncio.Future[None], str, int]:
    task = asyncio.ensure_future(dev.run())
    await until(lambda: dev.ptc is not None and dev.ptc.address is not None)
    assert dev.ptc is not None
    assert dev.ptc.address is not None
    return task, dev.ptc.address[0], dev.ptc.address[1]


async def stop(*tasks: asyncio.Future[None]) -> None:
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


def test_simulated_sensor_answers_ptc(recordings: Path) -> None:
    async def main() -> None:
        lp, gp = free_udp_port(), free_udp_port()
        dev = make_sim(lp, gp, calibration=recordings / CALIB)
        task, host, port = await started(dev)
        assert dev.status()["ptc"] == f"{host}:{port}"
        try:
            async with PtcClient(host, port) as ptc:
                text = await ptc.get_calibration()
                assert text == (recordings / CALIB).read_text(encoding="utf-8")
                cfg = await ptc.get_config()
                assert (cfg.spin_rate, cfg.return_mode, cfg.clock_source) == (600, "strongest",
                                                                              "gps")
                assert (cfg.dest_lidar_udp_port, cfg.dest_gps_udp_port) == (lp, gp)
                status = await ptc.get_status()
                assert (status.motor_speed_rpm, status.gps_pps_locked) == (600, True)
                with pytest.raises(PtcCommandError) as err:
                    await ptc.request(0x42)
                assert err.value.code == 5
                with pytest.raises(PtcCommandError) as err:
                    await ptc.request(0x17, struct.pack(">H", 900))
                assert err.value.code == 1
                with pytest.raises(ValueError, match="spin rate"):
                    await ptc.set_spin_rate(900)
                await ptc.set_clock_source("ptp")
                assert (await ptc.get_config()).clock_source == "ptp"
        finally:
            await stop(task)
        nominal = make_sim(lp, gp)
        el, az = parse_angles(nominal.control.calibration.decode())
        assert np.array_equal(el, np.arange(15.0, -17.0, -1.0))
        assert not az.any()

    asyncio.run(asyncio.wait_for(main(), 30))


def test_driver_reads_ptc_and_follows_a_switch_to_dual(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level("WARNING")
    frames: list = []

    async def main() -> Xt32Driver:
        lp, gp = free_udp_port(), free_udp_port()
        # in real time: a fast-forwarded standby would jump the sensor clock by minutes, which
        # the driver rightly takes for a clock step (no real head does that)
        dev = make_sim(lp, gp, speed=1)
        task, host, port = await started(dev)
        drv = Xt32Driver(SensorSpec("lidar", "hesai_xt32", Mount(), Xt32Options(
            listen=f"127.0.0.1:{lp}", gps_listen=f"127.0.0.1:{gp}", ptc_host=host,
            ptc_port=port, return_mode="strongest", rpm=600)))
        run = asyncio.ensure_future(drv.run(frames.append))
        try:
            await until(lambda: "ptc_status" in drv.notes and len(frames) >= 3)
            assert drv.notes["calibration"] == f"ptc://{host}:{port}"
            assert drv.notes["ptc_config"]["return_mode"] == "strongest"
            assert drv.notes["packets_per_frame"] == 250
            assert drv.expected_period_s == pytest.approx(0.1)
            async with PtcClient(host, port) as ptc:
                await ptc.set_return_mode("dual")
            await until(lambda: drv.notes.get("packets_per_frame") == 500)
            n = len(frames)
            await until(lambda: len(frames) >= n + 5)
            dual = frames[n:]
            assert all((f.return_id == 1).any() for f in dual)
            assert all(f.complete for f in dual)
            assert drv.notes["return_mode"] == "last_strongest"
            async with PtcClient(host, port) as ptc:
                await ptc.set_spin_rate(1200)
            await until(lambda: drv.notes.get("rpm") == 1200)
            assert drv.expected_period_s == pytest.approx(0.05)
            assert drv.notes["packets_per_frame"] == 250  # 1000 firings, 4 per dual packet
            async with PtcClient(host, port) as ptc:  # standby: the sensor stops sending
                await ptc.set_standby(True)
                await until(lambda: dev.standby)
                await asyncio.sleep(0.1)  # the revolution rendered before it is still sent
                sent = dev.counters["packets"]
                await asyncio.sleep(0.2)
                assert dev.counters["packets"] == sent
                assert (await ptc.get_status()).motor_speed_rpm == 0
                await ptc.set_standby(False)
            m = len(frames)
            await until(lambda: len(frames) >= m + 3)
        finally:
            await stop(run, task)
        return drv

    drv = asyncio.run(asyncio.wait_for(main(), 60))
    # settings changes kept the sequence whole
    assert drv.counters["sequence_gaps"] == 0, str(dict(drv.counters))
    # each difference reported once, however many rotations showed it
    mode_logs = [r for r in caplog.records if "return mode" in r.getMessage()]
    rpm_logs = [r for r in caplog.records if "rpm" in r.getMessage()]
    assert len(mode_logs) == 1
    assert len(rpm_logs) == 1
    assert drv.counters["mismatch_reports"] == 2
    assert "last_strongest" in drv.notes["mismatch"]["return_mode"]
    assert "1200" in drv.notes["mismatch"]["rpm"]


def test_recorded_ptc_calibration_replays(recordings: Path) -> None:
    """The calibration read over PTC is tapped as stream "calibration", so a replay through a
    decoder that starts from the nominal angles decodes exactly as the live driver did."""
    tapped: list[tuple[str, str, bytes, int]] = []
    frames: list = []

    async def main() -> Xt32Driver:
        lp, gp = free_udp_port(), free_udp_port()
        dev = make_sim(lp, gp, calibration=recordings / CALIB)
        task, host, port = await started(dev)
        drv = Xt32Driver(SensorSpec("lidar", "hesai_xt32", Mount(), Xt32Options(
            listen=f"127.0.0.1:{lp}", gps_listen=f"127.0.0.1:{gp}", ptc_host=host,
            ptc_port=port)))
        drv.tap = lambda *rec: tapped.append(rec)
        run = asyncio.ensure_future(drv.run(frames.append))
        try:
            await until(lambda: drv.notes["calibration"].startswith("ptc://")
                        and len(frames) >= 4)
        finally:
            await stop(run, task)
        return drv

    drv = asyncio.run(asyncio.wait_for(main(), 30))
    assert [r[1] for r in tapped].count("calibration") == 1
    assert next(r[2] for r in tapped if r[1] == "calibration") == (recordings / CALIB).read_bytes()

    def replay(records: list) -> list:
        dec = Xt32Decoder("lidar", drv.options, Xt32Calibration.load())  # nominal angles
        return [m for _, stream, payload, rx in records for m in dec.feed(stream, payload, rx)]

    same = replay(tapped)
    assert len(same) == len(frames)
    assert all((a.xyz == b.xyz).all() for a, b in zip(frames, same, strict=True))
    nominal = replay([r for r in tapped if r[1] != "calibration"])
    assert not (frames[-1].xyz == nominal[-1].xyz).all()


def test_changes_under_way_are_reported_once_each(caplog: pytest.LogCaptureFixture) -> None:
    """No expectation configured: a change between rotations is reported once per change."""
    caplog.set_level("WARNING")
    dev = make_sim(free_udp_port(), free_udp_port())
    dec = Xt32Decoder("lidar", Xt32Options(), Xt32Calibration.load())
    plan = ["strongest"] * 3 + ["dual"] * 3 + ["strongest"] * 3 + ["dual"] * 3
    for rev, mode in enumerate(plan):
        dev.control.return_mode = mode
        dev._apply_settings(rev)
        f = dev.render_frame(rev)
        for t, p in zip(f.packet_times_ns, f.packets, strict=True):
            dec.feed("points", p.tobytes(), int(t))
    logs = [r.getMessage() for r in caplog.records if "return mode" in r.getMessage()]
    assert logs == ["lidar: return mode changed from strongest to last_strongest",
                    "lidar: return mode changed from last_strongest to strongest"]
    assert dec.counters["mismatch_reports"] == 2
    assert dec.counters["sequence_gaps"] == 0
    assert dec.counters["frames"] == len(plan) - 1


def test_ptc_failure_falls_back_to_the_nominal_calibration() -> None:
    async def main() -> Xt32Driver:
        lp = free_udp_port()
        drv = Xt32Driver(SensorSpec("lidar", "hesai_xt32", Mount(), Xt32Options(
            listen=f"127.0.0.1:{lp}", gps_listen=None, ptc_host="127.0.0.1",
            ptc_port=free_udp_port(), ptc_timeout_s=0.5)))
        run = asyncio.ensure_future(drv.run(lambda m: None))
        await until(lambda: "ptc_errors" in drv.notes)
        await stop(run)
        return drv

    drv = asyncio.run(asyncio.wait_for(main(), 20))
    assert drv.notes["calibration"] == "drivers/data/PandarXT32_nominal_angles.csv"
    assert "connect" in drv.notes["ptc_errors"]
    assert "listen" in drv.notes  # the points socket was bound regardless


def test_push_tool_applies_a_yaml(tmp_path: Path) -> None:
    settings = tmp_path / "settings.yaml"
    out: list[str] = []

    async def main() -> None:
        lp, gp = free_udp_port(), free_udp_port()
        settings.write_text(yaml.safe_dump({
            "spin_rate": 1200, "return_mode": "dual", "clock_source": "ptp",
            "dest_ipaddr": "127.0.0.1", "dest_lidar_udp_port": lp,
            "dest_gps_udp_port": gp + 1, "sync": True, "sync_angle": 90,
            "standby_mode": False}))
        dev = make_sim(lp, gp)
        task, host, port = await started(dev)
        try:
            wanted = load_settings(settings)
            assert await push(host, wanted, port=port, dry_run=True, out=out.append) == 0
            changes = {line.split()[0] for line in out[:-1] if line.endswith(" change")}
            assert changes == {"spin_rate", "return_mode", "clock_source", "dest_gps_udp_port",
                               "sync", "sync_angle"}
            assert out[-1] == "6 setting(s) would change"
            out.clear()
            assert (await read_sensor_info(host, port)).config.spin_rate == 600  # type: ignore
            assert await push(host, wanted, port=port, settle_s=0, out=out.append) == 0
            cfg = (await read_sensor_info(host, port)).config
            assert cfg is not None
            assert (cfg.spin_rate, cfg.return_mode, cfg.clock_source) == (1200, "last_strongest",
                                                                          "ptp")
            assert (cfg.dest_gps_udp_port, cfg.sync, cfg.sync_angle) == (gp + 1, True, 90)
            assert out[-1] == "applied 6 setting(s); read back ok"
            out.clear()
            assert await push(host, wanted, port=port, settle_s=0, out=out.append) == 0
            assert out[-1] == "nothing to change"
            assert all(line.endswith(" unchanged") for line in out[:-1])
            await until(lambda: dev.rpm == 1200 and dev.return_mode == "dual")
            # the command line, as an operator runs it
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "firmware_configs.hesai_xt32.push", "--host", host,
                "--port", str(port), "--settle", "0", str(settings), cwd=REPO,
                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT)
            stdout, _ = await proc.communicate()
            assert proc.returncode == 0, stdout.decode()
            assert b"nothing to change" in stdout
        finally:
            await stop(task)

    asyncio.run(asyncio.wait_for(main(), 60))


def test_push_tool_rejects_a_bad_file(tmp_path: Path) -> None:
    from firmware_configs.hesai_xt32.push import main

    bad = tmp_path / "bad.yaml"
    bad.write_text("spin_rate: 900\nreturn_mode: brightest\ncolour: red\n")
    assert main(["--host", "127.0.0.1", str(bad)]) == 2
    shipped = load_settings(REPO / "firmware_configs" / "hesai_xt32" / "settings.yaml")
    assert shipped.wanted()["spin_rate"] == 600
    assert shipped.wanted()["dest_gps_udp_port"] == 10112  # pushed off the NMEA port (firmware_configs)
