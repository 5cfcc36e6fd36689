"""The MCAP recorder: what it writes, rotation, drops, and files cut short by a crash."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader

from edge.recording import MESSAGE_ENCODING, METADATA_NAME, Recorder
from edge.replay import RawPacket, expand, read_info, read_mcap

REPO = Path(__file__).resolve().parents[1]
T0 = 1_760_000_000_000_000_000


def packets(n: int, seed: int = 0) -> list[RawPacket]:
    """A mixed stream: LiDAR-sized packets on two streams of one sensor, NMEA on another."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        if i % 5 == 4:
            out.append(RawPacket("gnss", "nmea", f"$GPGGA,{i:06d}*00\r\n".encode(),
                                 T0 + i * 1_000_000))
        else:
            stream = "gps" if i % 7 == 3 else "points"
            body = rng.bytes(int(rng.integers(200, 1200)))
            out.append(RawPacket("lidar", stream, i.to_bytes(4, "little") + body,
                                 T0 + i * 1_000_000))
    return out


def record(tmp: Path, pkts: list[RawPacket], **kw) -> Recorder:
    rec = Recorder(tmp, metadata={"format": "edge-raw/1", "config": "{}"}, **kw)
    rec.start()
    for p in pkts:
        rec.tap(*p)
    rec.close()
    return rec


def test_finished_file_holds_every_packet_with_its_time(tmp_path):
    pkts = packets(2000)
    rec = record(tmp_path, pkts, chunk_kib=64,
                 channels={"lidar": ("points", "gps"), "gnss": ("nmea",)})
    assert rec.counters["messages"] == 2000
    assert rec.counters["dropped"] == 0
    (path,) = rec.files
    with open(path, "rb") as f:  # the ordinary, seeking reader: the file is finished
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics.message_count == 2000
        assert summary.statistics.chunk_count > 5  # small chunks, not one big one
        got = [(ch.topic, m.data, m.log_time, ch.message_encoding, ch.schema_id)
               for _, ch, m in reader.iter_messages(log_time_order=False)]
    assert [g[0] for g in got] == [f"/{p.sensor}/{p.stream}" for p in pkts]
    assert [g[1] for g in got] == [p.payload for p in pkts]
    assert [g[2] for g in got] == [p.rx_ns for p in pkts]
    assert {g[3] for g in got} == {MESSAGE_ENCODING}
    assert {g[4] for g in got} == {0}
    with open(path, "rb") as f:
        (meta,) = [m for m in make_reader(f).iter_metadata() if m.name == METADATA_NAME]
    assert meta.metadata["format"] == "edge-raw/1"
    assert meta.metadata["file_index"] == "0"


def test_rotation_makes_a_numbered_set_that_reads_as_one(tmp_path):
    pkts = packets(3000, seed=1)
    rec = record(tmp_path, pkts, rotate_mb=0.25, chunk_kib=16)
    assert len(rec.files) >= 4
    assert [p.name for p in rec.files] == sorted(p.name for p in rec.files)
    assert [p.name[-10:] for p in rec.files][:2] == ["_0000.mcap", "_0001.mcap"]
    for path in rec.files:  # each file is complete in itself: header, metadata, channels
        with open(path, "rb") as f:
            assert any(m.name == METADATA_NAME for m in make_reader(f).iter_metadata())
    counters: Counter[str] = Counter()
    got = [p for f in expand([tmp_path]) for p in read_mcap(f, counters)]
    assert got == pkts
    assert counters["truncated"] == 0


def test_tick_records_ride_beside_the_packets_and_read_back_as_a_plan(tmp_path):
    from edge.replay import read_plan

    pkts = packets(3000, seed=2)
    rec = Recorder(tmp_path, metadata={"format": "edge-raw/1", "config": "{}"}, rotate_mb=0.25,
                   chunk_kib=16)
    rec.start()
    for i, p in enumerate(pkts):
        rec.tap(*p)
        if i % 100 == 99:  # a tick after every hundred packets, across the rotations
            k = i // 100
            rec.note_tick(p.rx_ns, "full" if k % 2 else "coarse", [] if k % 3 == 2 else ["gnss"],
                          p.rx_ns + 5)
    rec.close()
    assert rec.counters["ticks"] == 30
    assert rec.counters["messages"] == 3000
    assert len(rec.files) >= 4
    counters: Counter[str] = Counter()
    assert [p for f in rec.files for p in read_mcap(f, counters)] == pkts  # not a packet
    assert counters["tick_records"] == 30
    assert counters["unknown_channel"] == 0
    plan = read_plan(rec.files)
    assert plan is not None
    assert len(plan) == 30
    assert plan.get(pkts[199].rx_ns) == ("full", ("gnss",), pkts[199].rx_ns + 5)
    assert plan.get(pkts[299].rx_ns) == ("coarse", (), pkts[299].rx_ns + 5)
    assert plan.skips(pkts[150].rx_ns)
    assert plan.skips(pkts[50].rx_ns)
    assert not plan.skips(pkts[2999].rx_ns + 1)  # after the last record: the replay's call
    assert read_plan([]) is None


def test_a_full_queue_drops_and_counts_without_blocking(tmp_path):
    rec = Recorder(tmp_path, queue_mib=1000 / 2**20)  # 1000 bytes
    for i in range(10):  # the writer thread is not running yet: nothing drains
        rec.tap("s", "d", bytes([i]) * 300, T0 + i)
    assert rec.counters["dropped"] == 7
    rec.start()
    rec.close()
    got = list(read_mcap(rec.files[0]))
    assert [p.payload[0] for p in got] == [0, 1, 2]
    rec.tap("s", "d", b"late", T0)  # after close: counted, not raised
    assert rec.counters["dropped"] == 8


def _messages_in(data: bytes) -> int:
    n = 0
    try:
        for r in StreamReader(io.BytesIO(data), skip_magic=True).records:
            n += isinstance(r, Message)
    except EndOfFile:
        pass
    return n


def test_a_file_cut_at_a_random_byte_replays_up_to_the_cut(tmp_path):
    pkts = packets(3000, seed=2)
    rec = record(tmp_path, pkts, chunk_kib=32)
    whole = rec.files[0].read_bytes()
    with open(rec.files[0], "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)
    rng = np.random.default_rng(7)
    cuts = [int(c) for c in rng.integers(200, len(whole), 12)] + [len(whole) - 5]
    for cut in cuts:
        cut_file = tmp_path / f"cut_{cut}.mcap"
        cut_file.write_bytes(whole[:cut])
        counters: Counter[str] = Counter()
        got = list(read_mcap(cut_file, counters))  # no exception, whatever the cut
        # every message of every chunk that lies wholly before the cut comes back, in order
        before = sum(_messages_in(whole[c.chunk_start_offset:c.chunk_start_offset + c.chunk_length])
                     for c in chunks if c.chunk_start_offset + c.chunk_length <= cut)
        assert len(got) >= before, (cut, len(got), before)
        assert got == pkts[:len(got)]
        assert counters["truncated"] == 1
        assert read_info([cut_file]) is not None  # the metadata precedes the data


CRASH = r"""
import sys, time
from edge.recording import Recorder
rec = Recorder(sys.argv[1], chunk_kib=8, flush_s=0.05, fsync_s=0,
               metadata={"format": "edge-raw/1", "config": "{}"})
rec.start()
i = 0
while True:
    rec.tap("lidar", "points", i.to_bytes(4, "little") * 100, 1_760_000_000_000_000_000 + i)
    i += 1
    if i % 50 == 0:
        print(i, flush=True)
        time.sleep(0.01)
"""


def test_a_recorder_killed_mid_write_leaves_a_readable_file(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", CRASH, str(tmp_path)], cwd=REPO,
                            stdout=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert proc.stdout is not None
        for line in proc.stdout:  # until it has written for a while
            if int(line) >= 3000:
                break
        time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    (path,) = expand([tmp_path])
    counters: Counter[str] = Counter()
    got = list(read_mcap(path, counters))
    assert counters["truncated"] == 1  # never finished: no footer
    assert len(got) >= 1000  # the closed chunks are all there ...
    ids = [int.from_bytes(p.payload[:4], "little") for p in got]
    assert ids == list(range(len(ids)))  # ... in order, none garbled
    assert json.loads(read_info([path]).metadata["config"]) == {}


def test_an_unusable_directory_fails_at_start(tmp_path):
    target = tmp_path / "file"
    target.write_text("not a directory")
    with pytest.raises(OSError, match="Not a directory|File exists"):
        Recorder(target / "sub").start()  # the daemon reports this at start-up (exit 2)


def test_a_full_disk_is_counted_not_raised(tmp_path, monkeypatch):
    real_open = open
    opened: list[str] = []

    def disk_full_after_first(path, mode="r", *args, **kwargs):
        opened.append(str(path))
        if len(opened) > 1:
            raise OSError(28, "No space left on device")
        return real_open(path, mode, *args, **kwargs)

    monkeypatch.setattr("edge.recording.open", disk_full_after_first, raising=False)
    pkts = packets(400, seed=4)
    rec = record(tmp_path, pkts, rotate_mb=0.05)  # the second file cannot be created
    assert rec.counters["write_errors"] >= 1
    assert "No space" in (rec.last_error or "")
    assert rec.counters["messages"] + rec.counters["dropped"] == len(pkts)
    assert 0 < rec.counters["messages"] < len(pkts)
    got = list(read_mcap(rec.files[0]))
    assert got == pkts[:len(got)]
    assert len(got) == rec.counters["messages"]


def test_a_second_recording_never_overwrites_the_first(tmp_path):
    first = record(tmp_path, packets(10))
    second = record(tmp_path, packets(20, seed=9))  # most likely within the same second
    assert set(first.files).isdisjoint(second.files)
    assert len(list(read_mcap(first.files[0]))) == 10
    assert len(list(read_mcap(second.files[0]))) == 20
