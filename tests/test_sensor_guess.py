"""Which driver a bare capture is for: the registry asks each driver's ``guess_replay``."""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import pytest
from pydantic import BaseModel

from edge.hookspecs import hookimpl
from edge.pcap import read_udp, write_pcap
from edge.plugins import build_registry
from edge.sensor_guess import (
    CaptureSummary,
    GuessError,
    ReplayGuess,
    guess_driver,
    guess_sensor_block,
    summarise_capture,
)

HESAI = Path("hesai") / "nebula_xt32_dual"


@pytest.fixture(scope="module")
def registry() -> Any:
    return build_registry(load_entry_points=False)


def test_summary_counts_sizes_per_port(recordings):
    cap = summarise_capture(recordings / "ouster" / "OS-2-128-U1_v2.3.0_1024x10.pcap")
    assert cap.datagrams == 74
    assert cap.ports == {7502: {24832: 64}, 7503: {48: 10}}
    assert len(cap.samples[(7502, 24832)]) == 3
    assert cap.describe() == "74 datagrams (port 7502: 64 x 24832 B; port 7503: 10 x 48 B)"
    assert summarise_capture(recordings / HESAI / "xt32_dual_4scans.pcap", limit=10).datagrams == 10


def test_candidates_same_stem_first_or_the_given_file(recordings, tmp_path):
    pcap = recordings / "ouster" / "OS-2-128-U1_v2.3.0_1024x10.pcap"
    found = summarise_capture(pcap).candidates(".json")
    assert found[0].name == "OS-2-128-U1_v2.3.0_1024x10.json"
    assert len(found) == 6
    given = summarise_capture(pcap, metadata=tmp_path / "x.txt")
    assert given.candidates(".json") == [tmp_path / "x.txt"]


def test_hesai_on_another_port_without_calibration(recordings, tmp_path, registry):
    pkts = [(p.t_ns, 10000, 2370, p.payload)
            for p in read_udp(recordings / HESAI / "xt32_dual_4scans.pcap")][:50]
    write_pcap(tmp_path / "moved.pcap", pkts)
    name, block, guess = guess_sensor_block(tmp_path / "moved.pcap", registry)
    assert (name, block) == ("hesai_xt32", {"driver": "hesai_xt32", "listen": "0.0.0.0:2370"})
    assert guess.reason == ("50 1080-byte protocol 6.1 packets to port 2370, nominal angles: "
                            "no calibration CSV beside it")
    # a 1080-byte datagram that is not an XT32 packet is no evidence
    write_pcap(tmp_path / "junk.pcap", [(1, 1, 2368, bytes(1080))])
    with pytest.raises(GuessError, match="port 2368: 1 x 1080 B"):
        guess_sensor_block(tmp_path / "junk.pcap", registry)


def test_ouster_ports_come_from_the_capture(recordings, registry):
    pcap = recordings / "ouster" / "shot_limiting_test.pcap"
    _, block, guess = guess_sensor_block(pcap, registry)
    assert block == {"driver": "ouster",
                     "metadata": str(recordings / "ouster" / "shot_limiting_test.json"),
                     "lidar_listen": "0.0.0.0:7702", "imu_listen": "0.0.0.0:7703"}
    assert guess.reason.startswith("metadata shot_limiting_test.json (OS-0-128 ")


def test_a_file_that_is_not_the_sensors_is_said(recordings, registry):
    pcap = recordings / HESAI / "xt32_dual_4scans.pcap"
    json = recordings / "ouster" / "shot_limiting_test.json"
    with pytest.raises(GuessError, match="needs an XT32 angle-correction CSV, which .*json is not"):
        guess_sensor_block(pcap, registry, metadata=json)


# -- a third-party driver is found the same way ---------------------------------------------

def _ours(capture: CaptureSummary) -> ReplayGuess | None:
    if capture.count(7000, 198) == 0:
        return None
    return ReplayGuess(0.5, f"{capture.count(7000, 198)} toy packets", {"listen": "0.0.0.0:7000"})


def _broken(capture: CaptureSummary) -> ReplayGuess | None:
    raise RuntimeError("a plugin bug")


class ToyOptions(BaseModel):
    listen: str = "0.0.0.0:7000"
    guess_replay: ClassVar = staticmethod(_ours)


class BrokenOptions(BaseModel):
    guess_replay: ClassVar = staticmethod(_broken)


class ToyPlugin:
    @hookimpl
    def edge_register_drivers(self, catalog: Any) -> None:
        catalog.add("toy_lidar", object, options=ToyOptions)
        catalog.add("broken", object, options=BrokenOptions)


def test_a_plugin_driver_guesses_its_own_capture(tmp_path, caplog):
    reg = build_registry([ToyPlugin()], load_entry_points=False)
    write_pcap(tmp_path / "toy.pcap", [(i, 40000, 7000, bytes(198)) for i in range(4)])
    cap = summarise_capture(tmp_path / "toy.pcap")
    guess = guess_driver(cap, reg)
    assert (guess.driver, guess.reason, guess.options) == (
        "toy_lidar", "4 toy packets", {"listen": "0.0.0.0:7000"})
    assert "the broken driver's guess failed" in caplog.text

    class Twin(ToyPlugin):
        @hookimpl
        def edge_register_drivers(self, catalog: Any) -> None:
            catalog.add("toy_twin", object, options=ToyOptions)

    reg = build_registry([ToyPlugin(), Twin()], load_entry_points=False)
    with pytest.raises(GuessError, match="could be toy_lidar .* or toy_twin"):
        guess_driver(cap, reg)
