"""A simulated AIS receiver on the own ship (a dAISy or Quark-elec box): ``!AIVDM`` over UDP
for every scenario target with an ``ais:`` block (the others are dark).

Schedules follow ITU-R M.1371's autonomous reporting intervals: class A sends type 1 every
10 s at 0-14 kn, 6 s at 14-23 kn, 2 s above, every 3 1/3 s at 0-14 kn and 2 s above while
changing course, and every 3 min when still (at anchor, moored); class B "CS" sends type 18
every 30 s above 2 kn and every 3 min below. Speed, course and rate of turn are the world's at
the fix (``World.target_course`` and friends), so a manoeuvring target reports its turn. Static data goes out
at start and every ``static_interval_s`` (6 min): class A type 5 (two sentences, a
multi-part message), class B type 24 part A and part B. Each transmission lands in a slot
jittered by ``slot_jitter_s``; its position is the antenna's (truth plus ``position_noise_m``
of GNSS error) at the transponder's latest 1 Hz GNSS fix, the whole UTC second the message's
``second`` field names, as a transponder reports its internal receiver's fix.
``first_report_within_s`` places every vessel's first position report within that much of the
start (default: within one reporting interval, uniformly, as a receiver switched on hears).

Faults for tests: ``drop_part_probability`` drops one part of a multi-part message,
``garbage_probability`` sends a garbage line or a sentence with a broken checksum after a
transmission. Encoded with pyais ``encode_dict`` (``sentence_type="VDM"``, every field set).
"""

from __future__ import annotations

import heapq
import math
import zlib
from typing import Any

import numpy as np
import pyais
from pydantic import BaseModel, ConfigDict, Field

from edge.hookspecs import hookimpl
from simulators.clock import NS, SimClock
from simulators.device import SimDevice, SimDeviceSpec, UdpSender
from simulators.world import AisTransponder, TargetSpec, World

KNOTS_PER_MPS = 3600.0 / 1852.0
STILL_MPS = 0.1
DEFAULT_SHIP_TYPE = {"motor_boat": 37, "sailing_boat": 36, "ship": 70, "buoy": 0, "quay": 0}


class AisSimOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    talker: str = Field("AI", min_length=2, max_length=2)
    position_noise_m: float = Field(3.0, ge=0, description="GNSS error of the transponders "
                                    "(1 sigma, horizontal)")
    speed_noise_mps: float = Field(0.05, ge=0, description="SOG error, 1 sigma")
    course_noise_deg: float = Field(1.0, ge=0, description="COG error, 1 sigma")
    slot_jitter_s: float = Field(0.5, ge=0, description="a transmission lands up to this "
                                 "late in its reporting interval (SOTDMA slot choice)")
    first_report_within_s: float | None = Field(
        None, gt=0, description="first position report of each vessel within this of the "
                                "start; default within its reporting interval")
    static_interval_s: float = Field(360.0, gt=0)
    receiver_latency_s: float = Field(0.05, ge=0, description="the receiver's output delay "
                                      "after the slot")
    one_sentence_per_datagram: bool = True
    drop_part_probability: float = Field(0.0, ge=0, le=1)
    garbage_probability: float = Field(0.0, ge=0, le=1)
    seed: int | None = Field(None, description="default: the scenario seed")
    source_port: int = Field(0, ge=0, le=65535)


def report_interval_s(ais: AisTransponder, speed_mps: float, turning: bool = False) -> float:
    """ITU-R M.1371 autonomous reporting interval of a vessel going straight or (class A)
    changing course."""
    kn = speed_mps * KNOTS_PER_MPS
    if ais.cls == "B":
        return 30.0 if kn > 2.0 else 180.0
    if speed_mps <= STILL_MPS:
        return 180.0
    if turning:
        return 10.0 / 3.0 if kn <= 14.0 else 2.0
    return 10.0 if kn <= 14.0 else 6.0 if kn <= 23.0 else 2.0


def rate_of_turn(turn_rad_s: float) -> float:
    """The type 1 ROT field in degrees per minute (pyais encodes it as ITU's 4.733 sqrt(ROT)),
    within the +-708 deg/min the field carries with a turn indicator; 0: not turning."""
    return max(-708.0, min(708.0, math.degrees(turn_rad_s) * 60.0))


class AisTransponderSim(SimDevice):
    """Every AIS-equipped target's transmissions as the receiver on the own ship hears them."""

    default_target = "127.0.0.1:10113"

    def __init__(self, spec: SimDeviceSpec, world: World, clock: SimClock) -> None:
        super().__init__(spec, world, clock)
        self.opts: AisSimOptions = spec.options  # type: ignore[assignment]
        seed = world.scenario.seed if self.opts.seed is None else self.opts.seed
        self.rng = np.random.default_rng([seed, zlib.crc32(spec.name.encode())])
        self.fitted = [(i, t) for i, t in enumerate(world.targets) if t.ais is not None]
        self._channel = 0
        self._seq = 0
        self.sent: list[tuple[int, str, int, int]] = []  # (t_ns, kind, mmsi, second): tests

    # --- messages -----------------------------------------------------------------------

    def _channel_next(self) -> str:
        self._channel ^= 1
        return "AB"[self._channel]

    def _encode(self, data: dict[str, Any], seq: bool = False) -> list[str]:
        seq_id = None
        if seq:
            seq_id = self._seq
            self._seq = (self._seq + 1) % 10
        return pyais.encode_dict(data, talker_id=self.opts.talker, sentence_type="VDM",
                                 radio_channel=self._channel_next(), seq_id=seq_id)

    def antenna(self, index: int, target: TargetSpec, t_ns: int) -> tuple[float, float]:
        """(lat, lon) of the target's AIS antenna at ``t_ns``, with its GNSS error."""
        ais = target.ais
        assert ais is not None
        ne = self.world.target_ned(t_ns)[index]
        c = float(self.world.target_course(t_ns)[index])
        n = ne[0] + math.cos(c) * ais.antenna_x - math.sin(c) * ais.antenna_y
        e = ne[1] + math.sin(c) * ais.antenna_x + math.cos(c) * ais.antenna_y
        sigma = self.opts.position_noise_m / math.sqrt(2.0)
        n, e = np.array([n, e]) + self.rng.normal(0.0, sigma, 2) * (sigma > 0)
        lat, lon, _ = self.world.frame.ned_to_geodetic(np.array([n, e, 0.0]))
        return float(lat), float(lon)

    def position_report(self, index: int, target: TargetSpec, t_tx_ns: int) -> list[str]:
        """Type 1 (class A) or 18 (class B) of the fix at the whole second before ``t_tx_ns``."""
        ais = target.ais
        assert ais is not None
        fix = t_tx_ns - t_tx_ns % NS
        lat, lon = self.antenna(index, target, fix)
        o = self.opts
        true_speed = float(self.world.target_speed(fix)[index])
        true_course = float(self.world.target_course_deg(fix)[index])
        speed = max(0.0, true_speed + self.rng.normal(0.0, o.speed_noise_mps))
        still = true_speed <= STILL_MPS
        course = 360.0 if still else (true_course + self.rng.normal(
            0.0, o.course_noise_deg)) % 360.0
        heading = int(round(true_course)) % 360
        turn = rate_of_turn(float(self.world.target_turn_rate(fix)[index]))
        second = int(fix // NS % 60)
        common = {"repeat": 0, "mmsi": ais.mmsi, "speed": round(speed * KNOTS_PER_MPS, 1),
                  "accuracy": 1, "lon": lon, "lat": lat, "course": round(course, 1),
                  "heading": heading, "second": second, "raim": 0, "radio": 0}
        if ais.cls == "A":
            status = ais.nav_status if ais.nav_status is not None else (1 if still else 0)
            data = {"msg_type": 1, "status": status, "turn": turn, "maneuver": 0, "spare_1": b"",
                    **common}
        else:
            data = {"msg_type": 18, "reserved_1": 0, "reserved_2": 0, "cs": 1, "display": 0,
                    "dsc": 1, "band": 1, "msg22": 1, "assigned": 0, **common}
        self.sent.append((t_tx_ns, f"type_{data['msg_type']}", ais.mmsi, second))
        return self._encode(data)

    def static_reports(self, target: TargetSpec) -> list[list[str]]:
        """Type 5 (one two-sentence message) or type 24 A and B (two messages)."""
        ais = target.ais
        assert ais is not None
        length, width, _ = target.dims()
        dims = {"to_bow": max(0, round(length / 2 - ais.antenna_x)),
                "to_stern": max(0, round(length / 2 + ais.antenna_x)),
                "to_port": max(0, round(width / 2 + ais.antenna_y)),
                "to_starboard": max(0, round(width / 2 - ais.antenna_y))}
        ship_type = ais.ship_type if ais.ship_type is not None else DEFAULT_SHIP_TYPE[target.cls]
        if ais.cls == "A":
            data = {"msg_type": 5, "repeat": 0, "mmsi": ais.mmsi, "ais_version": 2, "imo": 0,
                    "callsign": ais.callsign, "shipname": ais.name, "ship_type": ship_type,
                    **dims, "epfd": 1, "month": 0, "day": 0, "hour": 24, "minute": 60,
                    "draught": round(0.1 * length, 1), "destination": "", "dte": 0}
            return [self._encode(data, seq=True)]
        a = {"msg_type": 24, "repeat": 0, "mmsi": ais.mmsi, "partno": 0, "shipname": ais.name}
        b = {"msg_type": 24, "repeat": 0, "mmsi": ais.mmsi, "partno": 1,
             "ship_type": ship_type, "vendorid": "SIM", "model": 1, "serial": 1,
             "callsign": ais.callsign, **dims}
        return [self._encode(a), self._encode(b)]

    # --- faults and sending -------------------------------------------------------------

    def _faults(self, message: list[str]) -> list[str]:
        o = self.opts
        if len(message) > 1 and o.drop_part_probability and \
                self.rng.random() < o.drop_part_probability:
            drop = int(self.rng.integers(len(message)))
            self.counters["parts_dropped"] += 1
            message = [s for k, s in enumerate(message) if k != drop]
        if o.garbage_probability and self.rng.random() < o.garbage_probability:
            self.counters["garbage_lines"] += 1
            if self.rng.random() < 0.5:
                junk = bytes(self.rng.integers(32, 127, int(self.rng.integers(5, 60))).tolist())
                message = [*message, junk.decode("ascii")]
            else:
                broken = message[0][:-2] + ("00" if message[0][-2:] != "00" else "01")
                message = [*message, broken]
        return message

    def _send(self, sender: UdpSender, messages: list[list[str]]) -> None:
        lines = [(s + "\r\n").encode("ascii") for m in messages for s in self._faults(m)]
        sender.send(lines if self.opts.one_sentence_per_datagram else [b"".join(lines)])

    def _interval(self, index: int, target: TargetSpec, t_ns: int) -> float:
        assert target.ais is not None
        turning = bool(self.world.target_turn_rate(t_ns)[index] != 0)
        return report_interval_s(target.ais, float(self.world.target_speed(t_ns)[index]),
                                 turning)

    async def run(self) -> None:
        self.clock.join()
        sender = UdpSender(self.address, self.counters, self.opts.source_port)
        await sender.open()
        o = self.opts
        now = self.clock.now_ns()
        # (slot time, nominal time, target index, "pos" / "static"): slots are jittered off a
        # nominal grid, so the reporting intervals do not stretch
        due: list[tuple[int, int, int, str]] = []
        for index, target in self.fitted:
            window = o.first_report_within_s or self._interval(index, target, now)
            first = now + int(self.rng.uniform(0.0, window) * NS)
            heapq.heappush(due, (first, first, index, "pos"))
            static = first + int(self.rng.uniform(0.05, 1.0) * NS)
            heapq.heappush(due, (static, static, index, "static"))
        latency = int(o.receiver_latency_s * NS)
        try:
            while due:
                t, nominal, index, kind = heapq.heappop(due)
                await self.clock.sleep_until(t + latency)
                target = self.world.targets[index]
                if kind == "pos":
                    self._send(sender, [self.position_report(index, target, t)])
                    self.counters["position_reports"] += 1
                    period = self._interval(index, target, t)
                else:
                    self._send(sender, self.static_reports(target))
                    self.counters["static_reports"] += 1
                    period = o.static_interval_s
                nxt = nominal + int(period * NS)
                jitter = int(self.rng.uniform(0.0, o.slot_jitter_s) * NS)
                heapq.heappush(due, (nxt + jitter, nxt, index, kind))
            await self.clock.sleep_until(2**62)  # no transponder in the world: stay quiet
        finally:
            sender.close()


def make_ais_transponder(spec: SimDeviceSpec, world: World,
                         clock: SimClock) -> AisTransponderSim:
    return AisTransponderSim(spec, world, clock)


@hookimpl
def edge_register_simulators(catalog: Any) -> None:
    catalog.add("ais_transponder", make_ais_transponder, options=AisSimOptions,
                summary="AIS receiver: !AIVDM (types 1, 5, 18, 24) from the targets' "
                        "transponders over UDP")
