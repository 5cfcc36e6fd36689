"""Replay: recordings and captures through the drivers' decoders into the daemon's routing.

A toy LiDAR driver (its own framing, two streams) exercises the daemon's record and replay
modes; the real NMEA driver is recorded on UDP and on a pty and replayed to the same
messages; the real Hesai capture goes through ``edge replay --save``.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import struct
import time
from collections import Counter
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
from pydantic import BaseModel, ConfigDict

from drivers.nmea_gnss import NmeaGnssDriver, NmeaGnssOptions
from edge.config import Mount, SensorSpec, validate_config
from edge.daemon import EXIT_OK, Daemon
from edge.driver import Driver, Publish
from edge.hookspecs import hookimpl
from edge.messages import Bundle, Message, PointCloud, TargetReport
from edge.pcap import write_pcap
from edge.plugins import build_registry
from edge.recording import Recorder
from edge.replay import (
    ReplaySource,
    config_from_recording,
    expand,
    read_mcap,
    stream_ports,
)
from edge.strategy import StageClock
from tests.conftest import free_udp_port

T0 = 1_760_000_000_000_000_000
POINTS = 16


# -- a toy LiDAR: frame number + part + float32 xyz; a frame ends when the next begins ----------

class ToyOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    ROLE: ClassVar[str] = "lidar"
    listen: str = "127.0.0.1:7000"
    aux_port: int = 7001
    table: Path | None = None
    frames: int = 12
    parts: int = 4


def toy_packet(frame: int, part: int) -> bytes:
    rng = np.random.default_rng(frame * 100 + part)
    return struct.pack("<IH", frame, part) + rng.normal(0, 20, (POINTS, 3)).astype("<f4").tobytes()


class ToyDecoder:
    def __init__(self, sensor: str) -> None:
        self.sensor = sensor
        self.counters: Counter[str] = Counter()
        self.frame: int | None = None
        self.parts: list[np.ndarray] = []
        self.first_rx = 0

    def feed(self, stream: str, payload: bytes, rx_ns: int) -> list[Message]:
        if stream != "scan":
            self.counters[stream] += 1
            return []
        if len(payload) < 6 or (len(payload) - 6) % 12:
            self.counters["bad"] += 1
            return []
        frame = struct.unpack_from("<I", payload)[0]
        out: list[Message] = []
        if self.frame is not None and frame != self.frame:
            xyz = np.concatenate(self.parts).astype(np.float32)
            n = len(xyz)
            out.append(PointCloud(self.sensor, self.first_rx, xyz, np.full(n, self.first_rx),
                                  np.zeros(n, np.float32), np.zeros(n, np.uint16),
                                  np.zeros(n, np.uint8), frame_id=self.frame))
            self.parts = []
        if not self.parts:
            self.first_rx = rx_ns
        self.frame = frame
        self.parts.append(np.frombuffer(payload, "<f4", offset=6).reshape(-1, 3))
        return out


class ToyDriver(Driver):
    streams = ("scan", "aux")

    def __init__(self, spec: SensorSpec) -> None:
        super().__init__(spec)
        self.sent_all = asyncio.Event()

    def make_decoder(self) -> ToyDecoder:
        return ToyDecoder(self.name)

    async def run(self, publish: Publish) -> None:
        opts: Any = self.spec.options
        decoder = self.make_decoder()
        for frame in range(opts.frames):
            for part in range(opts.parts):
                for stream, data in (("scan", toy_packet(frame, part)), ("aux", b"aux")):
                    rx = time.time_ns()
                    self.raw(stream, data, rx)
                    for msg in decoder.feed(stream, data, rx):
                        publish(msg)
                await asyncio.sleep(0.001)
        self.sent_all.set()
        await asyncio.get_running_loop().create_future()


class ToyPlugin:
    def __init__(self) -> None:
        self.drivers: list[ToyDriver] = []

    def _make(self, spec: SensorSpec) -> ToyDriver:
        d = ToyDriver(spec)
        self.drivers.append(d)
        return d

    @hookimpl
    def edge_register_drivers(self, catalog: Any) -> None:
        catalog.add("toy_lidar", self._make, options=ToyOptions)


class RecordingPipeline:
    quality_levels = ("full",)

    def __init__(self) -> None:
        self.bundles: list[Bundle] = []

    def run_tick(self, bundle: Bundle, quality: int, clock: StageClock) -> TargetReport:
        self.bundles.append(bundle)
        return TargetReport(bundle.t_ns, bundle.nav)


@pytest.fixture
def toy() -> tuple[ToyPlugin, Any]:
    plugin = ToyPlugin()
    return plugin, build_registry([plugin], load_entry_points=False)


def toy_config(registry: Any, tmp: Path, **recording: Any) -> Any:
    table = tmp / "table.csv"
    table.write_text("channel,elevation\n0,1.5\n")
    data = {"sensors": {"bow": {"driver": "toy_lidar", "table": str(table),
                                "mount": {"x": 2.0}}},
            "recording": {"dir": str(tmp / "rec"), **recording}}
    return validate_config(data, registry)


def run_live(plugin: ToyPlugin, daemon: Daemon) -> int:
    async def main() -> int:
        task = asyncio.create_task(daemon.run())
        await asyncio.sleep(0)  # the daemon builds its drivers
        await asyncio.wait_for(plugin.drivers[-1].sent_all.wait(), 10)
        await asyncio.sleep(0.1)
        daemon.request_shutdown()
        return await task

    return asyncio.run(main())


def test_daemon_records_and_replays_the_same_frames(tmp_path, toy):
    plugin, registry = toy
    cfg = toy_config(registry, tmp_path, enabled=True, chunk_kib=4, rotate_mb=0.002)
    live = RecordingPipeline()
    daemon = Daemon(cfg, registry, pipeline=live)
    assert run_live(plugin, daemon) == EXIT_OK
    rec = daemon.status()["recording"]
    assert rec["counters"]["messages"] == 12 * 4 * 2
    assert rec["counters"].get("dropped", 0) == 0
    assert rec["files"] >= 2  # rotated

    # the configuration comes back from the recording alone, the table file with it
    os.remove(tmp_path / "table.csv")
    files = expand([tmp_path / "rec"])
    restored = config_from_recording(files, registry, tmp_path / "work")
    assert restored is not None
    opts: Any = restored.sensors["bow"].options
    assert opts.table.read_text() == "channel,elevation\n0,1.5\n"
    assert restored.sensors["bow"].mount.x == 2.0
    assert not restored.raw.recording.enabled
    assert restored.raw.status.file is None

    replayed = RecordingPipeline()
    source = ReplaySource(files, speed=None)
    daemon = Daemon(restored, registry, pipeline=replayed, replay=source)
    assert asyncio.run(daemon.run()) == EXIT_OK  # stops by itself when the replay is done
    assert source.counters["packets"] == 96
    assert source.counters["truncated"] == 0
    # as fast as possible, yet no frame dropped: all 11 closed frames, in order
    assert [b.clouds["bow"].frame_id for b in replayed.bundles] == list(range(11))
    by_t = {b.t_ns: b.clouds["bow"] for b in replayed.bundles}
    assert live.bundles
    assert all(b.t_ns in by_t for b in live.bundles)
    for b in live.bundles:
        np.testing.assert_array_equal(b.clouds["bow"].xyz, by_t[b.t_ns].xyz)
    assert "supervisor" not in daemon.status()["sensors"]["bow"]  # not run: replayed


def test_a_cut_recording_replays_up_to_the_cut(tmp_path, toy):
    plugin, registry = toy
    cfg = toy_config(registry, tmp_path, enabled=True, chunk_kib=4)
    assert run_live(plugin, Daemon(cfg, registry, pipeline=RecordingPipeline())) == EXIT_OK
    (path,) = expand([tmp_path / "rec"])
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(len(data) * 0.6)])
    full = list(read_mcap(path))
    pipe = RecordingPipeline()
    source = ReplaySource([cut], speed=None)
    assert asyncio.run(Daemon(cfg, registry, pipeline=pipe, replay=source).run()) == EXIT_OK
    assert source.counters["truncated"] == 1
    got = source.counters["packets"]
    assert 0 < got < len(full)
    frames = [b.clouds["bow"].frame_id for b in pipe.bundles]
    assert frames == list(range(len(frames)))
    assert frames


def test_paced_replay_keeps_order(tmp_path, toy):
    _, registry = toy
    cfg = toy_config(registry, tmp_path)
    rec = Recorder(tmp_path / "paced")
    rec.start()
    for frame in range(6):  # 6 frames 20 ms apart on the recorded clock
        for part in range(2):
            rec.tap("bow", "scan", toy_packet(frame, part), T0 + frame * 20_000_000 + part)
    rec.close()
    pipe = RecordingPipeline()
    source = ReplaySource([tmp_path / "paced"], speed=4.0)
    assert asyncio.run(Daemon(cfg, registry, pipeline=pipe, replay=source).run()) == EXIT_OK
    assert [b.t_ns for b in pipe.bundles] == sorted(b.t_ns for b in pipe.bundles)
    assert source.counters["packets"] == 12
    with pytest.raises(ValueError, match="positive"):
        ReplaySource([tmp_path], speed=0)


def test_a_capture_goes_to_sensors_by_destination_port(tmp_path, toy):
    plugin, registry = toy
    cfg = toy_config(registry, tmp_path)
    pkts = []
    for frame in range(5):
        for part in range(3):
            t = T0 + (frame * 3 + part) * 1_000_000
            pkts.append((t, 40000, 7000, toy_packet(frame, part)))
            pkts.append((t + 1, 40000, 7001, b"aux"))
    pkts.append((T0 + 10**9, 40000, 9999, b"someone else's"))
    write_pcap(tmp_path / "toy.pcap", pkts)
    seen: list[Message] = []
    pipe = RecordingPipeline()
    source = ReplaySource([tmp_path / "toy.pcap"], speed=None, on_message=seen.append)
    assert asyncio.run(Daemon(cfg, registry, pipeline=pipe, replay=source).run()) == EXIT_OK
    assert [m.frame_id for m in seen if isinstance(m, PointCloud)] == [0, 1, 2, 3]
    assert len(pipe.bundles) == 4
    assert source.counters["unmapped_datagrams"] == 1
    assert source.counters["unmapped_port_9999"] == 1
    assert stream_ports(plugin.drivers[-1]) == {7000: "scan", 7001: "aux"}


def test_hesai_ports_from_its_options():
    from drivers.hesai_xt32.driver import Xt32Driver, Xt32Options

    drv = Xt32Driver(SensorSpec("xt", "hesai_xt32", Mount(),
                                Xt32Options(listen="0.0.0.0:2369", gps_listen="0.0.0.0:10120")))
    assert stream_ports(drv) == {2369: "points", 10120: "gps"}


# -- the real NMEA driver: live on UDP / a pty with a recorder tapped in, then replayed ----------

def _sentences() -> list[bytes]:
    from edge.outputs.nmea import sentence

    now = time.gmtime()
    t = time.strftime("%H%M%S", now)
    d = time.strftime("%d%m%y", now)
    out = []
    for i in range(20):
        tt = f"{t}.{i % 10}0"
        out.append(sentence(f"GPGGA,{tt},6326.{2062 + i:04d},N,01023.5290,E,1,12,0.8,2.1,M,"
                            "40.5,M,,").encode() + b"\r\n")
        out.append(sentence(f"GPRMC,{tt},A,6326.2062,N,01023.5290,E,3.2,87.0,{d},,,A")
                   .encode() + b"\r\n")
        out.append(sentence(f"HCHDT,{80 + i}.5,T").encode() + b"\r\n")
    return out


async def _live_nmea(driver: NmeaGnssDriver, send: Any, want: int) -> list[Message]:
    got: list[Message] = []
    task = asyncio.create_task(driver.run(got.append))
    try:
        for _ in range(500):
            if "listen" in driver.notes or "port" in driver.notes:
                break
            await asyncio.sleep(0.01)
        await asyncio.get_running_loop().run_in_executor(None, send)
        for _ in range(500):
            if len(got) >= want:
                break
            await asyncio.sleep(0.01)
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
    return got


@pytest.mark.parametrize("link", ["udp", "serial"])
def test_nmea_gnss_replays_to_the_same_messages(tmp_path, link):
    lines = _sentences()
    master = slave = -1
    if link == "udp":
        port = free_udp_port()
        opts = NmeaGnssOptions(listen=f"127.0.0.1:{port}")

        def send() -> None:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                for line in lines:
                    s.sendto(line, ("127.0.0.1", port))
                    time.sleep(0.0005)
    else:
        master, slave = os.openpty()
        opts = NmeaGnssOptions(port=os.ttyname(slave))
        blob = b"".join(lines)

        def send() -> None:
            for i in range(0, len(blob), 23):  # pieces that split sentences, like a UART
                os.write(master, blob[i:i + 23])
                time.sleep(0.001)
    try:
        driver = NmeaGnssDriver(SensorSpec("gnss", "nmea_gnss", Mount(), opts))
        assert driver.streams == ("nmea",)
        rec = Recorder(tmp_path)
        rec.start()
        driver.tap = rec.tap
        live = asyncio.run(_live_nmea(driver, send, want=60))
        rec.close()
    finally:
        if master >= 0:
            os.close(master)
            os.close(slave)
    assert len(live) == 60  # 20 x (fix, velocity, heading)
    decoder = NmeaGnssDriver(SensorSpec("gnss", "nmea_gnss", Mount(), opts)).make_decoder()
    raw = list(read_mcap(rec.files[0]))
    assert {(p.sensor, p.stream) for p in raw} == {("gnss", "nmea")}
    assert b"".join(p.payload for p in raw) == b"".join(lines)
    replayed = [m for p in raw for m in decoder.feed(p.stream, p.payload, p.rx_ns)]
    assert replayed == live
    assert decoder.feed("other", b"$GPGGA", T0) == []


# -- the real Hesai capture: edge replay --save writes what the decoder decoded ----------------

def _decoded_frames(pcap: Path) -> list[PointCloud]:
    from drivers.hesai_xt32.driver import Xt32Driver, Xt32Options
    from edge.pcap import read_udp

    drv = Xt32Driver(SensorSpec("hesai_xt32", "hesai_xt32", Mount(), Xt32Options()))
    dec = drv.make_decoder()
    out = []
    for pkt in read_udp(pcap, dst_port=2368):
        out += [m for m in dec.feed("points", pkt.payload, pkt.t_ns) if isinstance(m, PointCloud)]
    return out


@pytest.mark.parametrize("frame", ["sensor", "frd"])
@pytest.mark.parametrize("suffix", [".pcd", ".ply"])
def test_hesai_capture_saves_each_frame(tmp_path, recordings, suffix, frame, capsys):
    from edge.cli import main
    from edge.pointcloud_io import read_cloud

    pcap = recordings / "hesai" / "nebula_xt32_dual" / "xt32_dual_4scans.pcap"
    pattern = str(tmp_path / "out" / ("frame_{n:03d}" + suffix))
    assert main(["--log-level", "WARNING", "replay", str(pcap), "--driver", "hesai_xt32",
                 "--fast", "--save", pattern, "--extra-fields", "--frame", frame]) == 0
    assert "frames saved" in capsys.readouterr().out
    frames = _decoded_frames(pcap)
    files = sorted((tmp_path / "out").iterdir())
    assert len(frames) >= 3
    assert [f.name for f in files] == [
        f"frame_{i:03d}{suffix}" for i in range(len(frames))]
    # z-up files (y -> -y, z -> -z); --frame frd: the decoder's FRD, float32 in and out
    flip = np.array([1, -1, -1] if frame == "sensor" else [1, 1, 1], np.float32)
    for cloud, path in zip(frames, files, strict=True):
        got = read_cloud(path)
        assert len(got["x"]) == len(cloud) > 10000
        xyz = np.stack([got["x"], got["y"], got["z"]], axis=1)
        np.testing.assert_array_equal(xyz, cloud.xyz * flip)
        np.testing.assert_array_equal(got["intensity"], cloud.intensity)
        np.testing.assert_array_equal(got["channel"], cloud.channel)


def test_replay_needs_a_config_for_a_recording_without_one(tmp_path, recordings, capsys):
    from edge.cli import main

    rec = Recorder(tmp_path / "bare")  # no configuration stored
    rec.start()
    rec.tap("bow", "scan", toy_packet(0, 0), T0)
    rec.close()
    assert main(["replay", str(tmp_path / "bare"), "--fast"]) == 2
    assert "-c CONFIG" in capsys.readouterr().err
    pcap = recordings / "hesai" / "nebula_xt32_dual" / "xt32_dual_4scans.pcap"
    assert main(["replay", str(tmp_path / "nothing.mcap")]) == 2
    assert main(["replay", str(pcap), "--driver", "hesai_xt32", "--save", "x.txt"]) == 2
    assert main(["replay", str(pcap), "--metadata", str(tmp_path / "missing.csv")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_targets_log_is_json_lines(tmp_path):
    from edge.cli import _ReportLog

    log = _ReportLog(str(tmp_path / "t.jsonl"))
    log(TargetReport(5, None))
    log.close()
    assert json.loads((tmp_path / "t.jsonl").read_text()) == {"t_ns": 5, "own": None,
                                                              "targets": []}


# -- the whole appliance: simulators -> edge record -> edge replay, same targets ------------

def _reports(path: Path) -> dict[int, list[dict[str, Any]]]:
    return {r["t_ns"]: r["targets"] for r in map(json.loads, path.read_text().splitlines())}


def _same_targets(a: list[dict[str, Any]], b: list[dict[str, Any]], tol_m: float) -> bool:
    if sorted(t["id"] for t in a) != sorted(t["id"] for t in b):
        return False
    from edge.geo import range_bearing

    other = {t["id"]: t for t in b}
    return all(range_bearing(t["lat_deg"], t["lon_deg"], other[t["id"]]["lat_deg"],
                             other[t["id"]]["lon_deg"])[0] <= tol_m for t in a)


@pytest.mark.integration
def test_simulated_boat_recorded_then_replayed_finds_the_same_targets(tmp_path):
    import subprocess
    import sys

    import yaml

    from tests.test_integration import Harness

    h = Harness(tmp_path)
    try:
        cfg = yaml.safe_load(h.config.read_text())
        # several files in seconds, even when a loaded CPU lets the simulator send a third
        # of its frames
        cfg["recording"] = {"rotate_mb": 0.3, "chunk_kib": 64}
        h.config.write_text(yaml.safe_dump(cfg))
        h.start_sim(seconds=30)
        rec_dir, live_log = tmp_path / "rec", tmp_path / "live.jsonl"
        recorder = h._spawn("record", "-c", str(h.config), "-o", str(rec_dir), "--seconds", "7",
                            "--targets", str(live_log), log="record.log")
        assert recorder.wait(timeout=30) == 0, h.logs()
    finally:
        h.close()
    files = expand([rec_dir])
    assert len(files) >= 3, h.logs()  # rotated

    def replay(*args: str, out: str) -> dict[int, list[dict[str, Any]]]:
        log = tmp_path / out
        proc = subprocess.run([sys.executable, "-m", "edge.cli", "--log-level", "WARNING",
                               "replay", *args, "--fast", "--no-outputs", "--targets", str(log)],
                              cwd=Path(__file__).resolve().parents[1], capture_output=True,
                              text=True, timeout=60)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        said.append(proc.stdout)
        return _reports(log)

    said: list[str] = []
    live = _reports(live_log)
    # the configuration from the recording, and the live daemon's ticks: the frames it took
    # (a busy CPU drops some), each at the quality its budget chose
    again = replay(str(rec_dir), out="replay.jsonl")
    assert "recorded ticks" in said[-1], said[-1]
    assert len(live) >= 20, h.logs()
    assert max(len(t) for t in live.values()) >= 3, h.logs()
    common = [t for t in live if t in again]
    assert len(common) >= 0.9 * len(live)
    same = sum(_same_targets(live[t], again[t], tol_m=0.5) for t in common)
    assert same >= 0.9 * len(common), (same, len(common))

    # the first file cut at a random byte, as a crash leaves it: replays to the cut. A file
    # rotates past 0.3 MB of compressed chunks, so its last quarter starts past a whole LiDAR
    # frame however the CPU load spread the camera and GNSS records through it.
    rng = np.random.default_rng()
    data = files[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    at = int(rng.integers(3 * len(data) // 4, len(data)))
    cut.write_bytes(data[:at])
    # decided afresh (--replan: every frame, full quality), a replay is a function of the
    # packets: the cut one's reports are the whole recording's up to the cut, every one
    # (the live ticks' records may not have reached the first file yet)
    replan = replay(str(rec_dir), "--replan", out="replan.jsonl")
    assert "recorded ticks" not in said[-1], said[-1]
    part = replay(str(cut), "--replan", out="cut.jsonl")
    whole = replay(str(files[0]), "--replan", out="first.jsonl")
    assert 1 <= len(part) <= len(whole), f"cut at byte {at} of {len(data)}"
    order = sorted(replan)
    assert list(part) == order[:len(part)], f"cut at byte {at} of {len(data)}"
    assert all(part[t] == replan[t] for t in part)  # every report up to the cut, the same


OUSTER = ["OS-1-32-G_v2.1.1_1024x10", "OS-2-128-U1_v2.3.0_1024x10",
          ("OS-1-64_1024x10_fw20", "OS-1-64_sensor_config_reduced")]


@pytest.mark.parametrize("name", OUSTER, ids=lambda n: n if isinstance(n, str) else n[0])
def test_ouster_capture_saves_each_frame(tmp_path, recordings, name):
    ouster = pytest.importorskip("drivers.ouster.driver")
    from edge.cli import build_parser
    from edge.pcap import read_udp
    from edge.plugins import BUILTIN_PLUGINS
    from edge.pointcloud_io import read_cloud

    pcap_name, meta_name = (name, name) if isinstance(name, str) else name
    pcap = recordings / "ouster" / f"{pcap_name}.pcap"
    meta = recordings / "ouster" / f"{meta_name}.json"
    registry = build_registry([] if "drivers.ouster" in BUILTIN_PLUGINS else ["drivers.ouster"])
    parser, handlers = build_parser(registry)
    args = parser.parse_args(["replay", str(pcap), "--driver", "ouster", "--metadata", str(meta),
                              "--fast", "--save", str(tmp_path / "o" / "f_{n}.pcd")])
    assert handlers["replay"](args) == 0

    drv = ouster.OusterDriver(SensorSpec("ouster", "ouster", Mount(),
                                         ouster.OusterOptions(metadata=meta)))
    dec = drv.make_decoder()
    frames = [m for p in read_udp(pcap) if p.dst_port in (7502, 7503)
              for m in dec.feed("lidar" if p.dst_port == 7502 else "imu", p.payload, p.t_ns)
              if isinstance(m, PointCloud)]
    files = sorted((tmp_path / "o").iterdir())
    assert frames
    assert len(files) == len(frames)
    for frame, path in zip(frames, files, strict=True):
        got = read_cloud(path)
        assert len(got["x"]) == len(frame) > 1000
        np.testing.assert_array_equal(np.stack([got["x"], got["y"], got["z"]], axis=1),
                                      frame.xyz * np.array([1, -1, -1], np.float32))


# -- saved files are the right way up: read back without edge.pointcloud_io -----------------

def _read_file(path: Path) -> np.ndarray:
    """The records of a binary PCD or binary little-endian PLY, from its header alone."""
    data = path.read_bytes()
    pcd = path.suffix == ".pcd"
    head, body = data.split(b"DATA binary\n" if pcd else b"end_header\n", 1)
    lines = head.decode("ascii").splitlines()
    if pcd:
        kv = {ln.split()[0]: ln.split()[1:] for ln in lines if ln and not ln.startswith("#")}
        fields = [(n, f"<{t.lower()}{size}")
                  for n, size, t in zip(kv["FIELDS"], kv["SIZE"], kv["TYPE"], strict=True)]
    else:
        assert lines[1] == "format binary_little_endian 1.0"
        ply = {"float": "<f4", "uint": "<u4", "ushort": "<u2"}
        fields = [(ln.split()[2], ply[ln.split()[1]]) for ln in lines
                  if ln.startswith("property")]
    return np.frombuffer(body, np.dtype(fields))


def _xyz(rec: np.ndarray) -> np.ndarray:
    return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)


def _nebula_reference(recordings: Path) -> np.ndarray:
    """tier4/nebula's decoded 4th rotation: Hesai native axes, x right, y forward, z up."""
    raw = (recordings / "hesai" / "nebula_xt32_dual" / "1673400678101968885.pcd").read_bytes()
    return np.frombuffer(raw.split(b"DATA binary\n", 1)[1], "<f4").reshape(-1, 3)


def _matches_nebula(xyz_flu: np.ndarray, ref: np.ndarray) -> bool:
    """Same points as nebula's: x forward, y left, z up is its (y, -x, z), nothing flipped."""
    from scipy.spatial import cKDTree

    native = np.stack([-xyz_flu[:, 1], xyz_flu[:, 0], xyz_flu[:, 2]], axis=1)
    return (len(native) == len(ref) and cKDTree(ref).query(native)[0].max() < 1e-3
            and cKDTree(native).query(ref)[0].max() < 1e-3)


@pytest.mark.parametrize("suffix", [".pcd", ".ply"])
def test_saved_hesai_clouds_are_z_up(tmp_path, recordings, suffix):
    from edge.cli import main

    base = recordings / "hesai" / "nebula_xt32_dual"
    assert main(["--log-level", "WARNING", "replay", str(base / "xt32_dual_4scans.pcap"),
                 "--driver", "hesai_xt32", "--metadata", str(base / "PandarXT32.csv"), "--fast",
                 "--extra-fields", "--save", str(tmp_path / f"f_{{n}}{suffix}")]) == 0
    rec = _read_file(tmp_path / f"f_3{suffix}")
    assert b"axes FLU" in (tmp_path / f"f_3{suffix}").read_bytes()[:400]
    # nebula (a ROS driver, z up) decoded the same rotation: the same points
    assert _matches_nebula(_xyz(rec), _nebula_reference(recordings))
    # the top laser (+15 deg) looks up, the bottom one (-16 deg) down
    assert np.mean(rec["z"][rec["channel"] == 0] > 0) > 0.99
    assert np.mean(rec["z"][rec["channel"] == 31] < 0) > 0.99


# ouster-sdk 1.0.1's XYZLut, first complete frame, mean of the valid points in its sensor frame
# (x forward, y left, z up), from /work/shared/reference/lidar-formats.md
OUSTER_SDK_MEAN_XYZ = {
    "OS-1-64_1024x10_fw20": (0.191248, 1.248951, 0.426872),
    "OS-1-32-G_v2.1.1_1024x10": (1.007993, 0.910800, -0.072405),
    "OS-2-128-U1_v2.3.0_1024x10": (-0.419193, -0.808490, 0.588309),
}


@pytest.mark.parametrize("name", sorted(OUSTER_SDK_MEAN_XYZ))
def test_saved_ouster_clouds_are_z_up(tmp_path, recordings, name, capsys):
    from edge.cli import main

    # no --driver: found from the metadata beside the capture
    out = tmp_path / "f.ply"
    assert main(["--log-level", "WARNING", "replay", str(recordings / "ouster" / f"{name}.pcap"),
                 "--fast", "--extra-fields", "--save", str(out)]) == 0
    assert "replay: guessed driver ouster from metadata" in capsys.readouterr().out
    rec = _read_file(tmp_path / "f_00000.ply")
    np.testing.assert_allclose(_xyz(rec).mean(axis=0), OUSTER_SDK_MEAN_XYZ[name], atol=2e-5)
    assert np.mean(rec["z"][rec["channel"] == 0] > 0) > 0.95  # the highest beam looks up
    assert np.mean(rec["z"][rec["channel"] == rec["channel"].max()] < 0) > 0.95


def test_body_frame_applies_the_mount(tmp_path, recordings):
    from edge.cli import main

    base = recordings / "hesai" / "nebula_xt32_dual"
    cfg = tmp_path / "boat.yaml"
    # 2 m above the body origin, turned to face starboard
    cfg.write_text(f"sensors:\n  mast:\n    driver: hesai_xt32\n"
                   f"    calibration: {base / 'PandarXT32.csv'}\n"
                   f"    mount: {{z: -2.0, yaw: 90}}\n")
    for frame in ("sensor", "body"):
        assert main(["--log-level", "WARNING", "replay", str(base / "xt32_dual_4scans.pcap"),
                     "-c", str(cfg), "--no-outputs", "--fast", "--frame", frame,
                     "--save", str(tmp_path / frame / "f_{n}.pcd")]) == 0
    sensor = _xyz(_read_file(tmp_path / "sensor" / "f_3.pcd"))
    body_file = tmp_path / "body" / "f_3.pcd"
    assert b"frame body axes FLU" in body_file.read_bytes()[:400]
    body = _xyz(_read_file(body_file))
    # ahead of the sensor is starboard (-y) of the boat, left of it is ahead; 2 m higher
    expect = np.stack([sensor[:, 1], -sensor[:, 0], sensor[:, 2] + 2.0], axis=1)
    np.testing.assert_allclose(body, expect, atol=1e-4)


# -- edge replay finds the sensor by itself -----------------------------------------------

def test_replay_guesses_the_hesai_and_its_calibration(tmp_path, recordings, capsys):
    from edge.cli import main

    pcap = recordings / "hesai" / "nebula_xt32_dual" / "xt32_dual_4scans.pcap"
    assert main(["--log-level", "WARNING", "replay", str(pcap), "--fast",
                 "--save", str(tmp_path / "f_{n}.pcd")]) == 0
    out = capsys.readouterr().out
    assert ("replay: guessed driver hesai_xt32 from calibration PandarXT32.csv, 2000 "
            "1080-byte protocol 6.1 packets to port 2368") in out
    # decoded with that calibration: the very points nebula decoded with it
    assert _matches_nebula(_xyz(_read_file(tmp_path / "f_3.pcd")), _nebula_reference(recordings))


@pytest.mark.parametrize("name", ["OS-1-32-G_v2.1.1_1024x10", "OS-1-64_1024x10_fw20"])
def test_replay_guesses_the_ouster_metadata_beside_it(tmp_path, recordings, name, capsys):
    from edge.cli import main

    pcap = recordings / "ouster" / f"{name}.pcap"
    # the same-stem JSON, or the one JSON of five there whose packet size is in the capture
    meta = {"OS-1-64_1024x10_fw20": "OS-1-64_sensor_config_reduced.json"}.get(name,
                                                                          f"{name}.json")
    assert main(["--log-level", "WARNING", "replay", str(pcap), "--fast",
                 "--save", str(tmp_path / "g.pcd")]) == 0
    assert f"replay: guessed driver ouster from metadata {meta} (" in capsys.readouterr().out
    assert main(["--log-level", "WARNING", "replay", str(pcap), "--fast", "--driver", "ouster",
                 "--metadata", str(recordings / "ouster" / meta),
                 "--save", str(tmp_path / "d.pcd")]) == 0
    assert (tmp_path / "g_00000.pcd").read_bytes() == (tmp_path / "d_00000.pcd").read_bytes()


def test_replay_says_what_it_saw_when_no_driver_fits(tmp_path, recordings, capsys):
    from edge.cli import main

    write_pcap(tmp_path / "toy.pcap", [(T0 + i, 40000, 7000, toy_packet(i, 0)) for i in range(5)]
               + [(T0 + 9, 40000, 9999, b"someone else's")])
    assert main(["replay", str(tmp_path / "toy.pcap"), "--fast"]) == 2
    err = capsys.readouterr().err
    assert "cannot tell which sensor toy.pcap is from" in err
    assert "port 7000: 5 x 198 B" in err
    assert "port 9999: 1 x 14 B" in err
    assert "no driver recognised them (asked: hesai_xt32, ouster)" in err
    assert ("(drivers: ais, camera, gpsd, hesai_xt32, mavlink, nmea_gnss, ouster, pps, "
            "sbg_ellipse") in err
    assert "--driver NAME" in err

    # Ouster packets without their metadata: named, and what is missing said
    alone = tmp_path / "alone"
    alone.mkdir()
    (alone / "cap.pcap").write_bytes(
        (recordings / "ouster" / "OS-1-64_1024x10_fw20.pcap").read_bytes())
    assert main(["replay", str(alone / "cap.pcap"), "--fast"]) == 2
    err = capsys.readouterr().err
    assert "looks like ouster (12608-byte packets to 7502 (64 ch LEGACY))" in err
    assert "--metadata FILE" in err
    meta = recordings / "ouster" / "OS-1-64_sensor_config_reduced.json"
    assert main(["--log-level", "WARNING", "replay", str(alone / "cap.pcap"), "--fast",
                 "--metadata", str(meta)]) == 0
    assert "replay: guessed driver ouster from metadata" in capsys.readouterr().out
