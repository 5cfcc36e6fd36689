"""Read UDP datagrams out of pcap and pcapng captures; write classic pcap.

Reads classic libpcap (both byte orders, µs and ns magic) and pcapng (SHB, IDB, EPB, SPB and
the obsolete PB; per-interface link type, ``if_tsresol`` and ``if_tsoffset``; several sections
of either byte order) from any binary file object with ``read(n)``; nothing seeks. Link
layers: Ethernet (with 802.1Q/802.1ad tags), raw IP (101, 228, 229), Linux cooked SLL (113)
and SLL2 (276), BSD loopback (0, 108). IPv4 fragments are reassembled; IPv6 fragments are
counted and skipped. A file cut short stops the iteration cleanly and is counted in
``counters["truncated"]``; a file that is not a capture at all raises DecodeError.
"""

from __future__ import annotations

import struct
from collections import Counter, OrderedDict
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import BinaryIO, NamedTuple

from edge.errors import DecodeError

PCAP_MAGIC_US = 0xA1B2C3D4
PCAP_MAGIC_NS = 0xA1B23C4D
PCAPNG_SHB = 0x0A0D0D0A
PCAPNG_BOM = 0x1A2B3C4D

LINKTYPE_NULL = 0
LINKTYPE_ETHERNET = 1
LINKTYPE_RAW = 101
LINKTYPE_LOOP = 108
LINKTYPE_LINUX_SLL = 113
LINKTYPE_IPV4 = 228
LINKTYPE_IPV6 = 229
LINKTYPE_LINUX_SLL2 = 276

_ETH_IPV4, _ETH_IPV6 = 0x0800, 0x86DD
_VLAN_TYPES = (0x8100, 0x88A8, 0x9100)
_IPV6_EXT = (0, 43, 60)  # hop-by-hop, routing, destination options
_MAX_BLOCK = 64 * 1024 * 1024
_MAX_PENDING_FRAGMENTS = 64


class UdpPacket(NamedTuple):
    """One UDP datagram from a capture."""

    t_ns: int  # capture time, UTC ns
    src_port: int
    dst_port: int
    payload: bytes


class _Reassembly:
    """IPv4 fragments of one datagram (RFC 791), keyed by (src, dst, id, protocol)."""

    def __init__(self) -> None:
        self.parts: dict[int, bytes] = {}
        self.total: int | None = None

    def add(self, offset: int, data: bytes, more: bool) -> bytes | None:
        """Add one fragment; the whole datagram once every byte has arrived, else None."""
        self.parts[offset] = data
        if not more:
            self.total = offset + len(data)
        if self.total is None:
            return None
        out = bytearray(self.total)
        covered = 0
        for off in sorted(self.parts):
            if off > covered:
                return None  # a hole: wait for more fragments
            chunk = self.parts[off][: max(self.total - off, 0)]
            out[off:off + len(chunk)] = chunk
            covered = max(covered, off + len(chunk))
        return bytes(out) if covered >= self.total else None


class PcapReader:
    """Iterate the UDP datagrams of a capture; ``counters`` says what was skipped and why."""

    def __init__(self, f: BinaryIO) -> None:
        self._f = f
        self.counters: Counter[str] = Counter()
        self._fragments: OrderedDict[tuple[bytes, bytes, int, int], _Reassembly] = OrderedDict()
        head = f.read(4)
        if len(head) < 4:
            raise DecodeError(f"not a capture file: only {len(head)} bytes")
        self._head = head
        le, be = struct.unpack("<I", head)[0], struct.unpack(">I", head)[0]
        if PCAP_MAGIC_US in (le, be) or PCAP_MAGIC_NS in (le, be):
            self.format = "pcap"
        elif le == PCAPNG_SHB:
            self.format = "pcapng"
        else:
            raise DecodeError(f"not a pcap or pcapng file (magic {head.hex()})")

    def __iter__(self) -> Iterator[UdpPacket]:
        for t_ns, linktype, frame in self.frames():
            udp = self.udp_from_frame(linktype, frame)
            if udp is not None:
                yield UdpPacket(t_ns, *udp)

    # -- containers ------------------------------------------------------------------------

    def frames(self) -> Iterator[tuple[int, int, bytes]]:
        """(t_ns, linktype, captured frame bytes) for every packet record."""
        if self.format == "pcap":
            yield from self._pcap_frames()
        else:
            yield from self._pcapng_frames()

    def _read(self, n: int) -> bytes | None:
        data = self._f.read(n)
        if len(data) < n:
            self.counters["truncated"] += 1
            return None
        return data

    def _pcap_frames(self) -> Iterator[tuple[int, int, bytes]]:
        rest = self._read(20)
        if rest is None:
            return
        magic = self._head
        order = "<" if struct.unpack("<I", magic)[0] in (PCAP_MAGIC_US, PCAP_MAGIC_NS) else ">"
        ns = struct.unpack(order + "I", magic)[0] == PCAP_MAGIC_NS
        linktype = struct.unpack_from(order + "I", rest, 16)[0] & 0xFFFF
        rec = struct.Struct(order + "IIII")
        frac = 1 if ns else 1000
        while True:
            head = self._f.read(16)
            if len(head) < 16:
                if head:
                    self.counters["truncated"] += 1
                return
            sec, sub, incl, orig = rec.unpack(head)
            if incl > _MAX_BLOCK:
                self.counters["corrupt"] += 1
                return
            data = self._read(incl)
            if data is None:
                return
            if incl < orig:
                self.counters["snapped"] += 1
            yield sec * 1_000_000_000 + sub * frac, linktype, data

    def _pcapng_frames(self) -> Iterator[tuple[int, int, bytes]]:
        order = "<"
        interfaces: list[tuple[int, int, int, int]] = []  # linktype, units/s, offset_s, snaplen
        last_t = 0  # simple packet blocks carry no time: they get the previous packet's
        first = True
        while True:
            head = self._head if first else self._f.read(4)
            first = False
            if len(head) < 4:
                if head:
                    self.counters["truncated"] += 1
                return
            rest = self._read(8 if struct.unpack("<I", head)[0] == PCAPNG_SHB else 4)
            if rest is None:
                return
            if struct.unpack("<I", head)[0] == PCAPNG_SHB:
                bom = rest[4:8]
                if struct.unpack("<I", bom)[0] == PCAPNG_BOM:
                    order = "<"
                elif struct.unpack(">I", bom)[0] == PCAPNG_BOM:
                    order = ">"
                else:
                    raise DecodeError(f"pcapng section with a bad byte-order magic {bom.hex()}")
                interfaces = []
                length = struct.unpack(order + "I", rest[:4])[0]
                body_have = 4
            else:
                length = struct.unpack(order + "I", rest)[0]
                body_have = 0
            btype = struct.unpack(order + "I", head)[0]
            if length < 12 or length % 4 or length > _MAX_BLOCK:
                self.counters["corrupt"] += 1
                return
            body = self._read(length - 12 - body_have)
            if body is None or self._read(4) is None:
                return
            if btype == PCAPNG_SHB:
                continue
            if btype == 1:
                interfaces.append(_parse_idb(body, order))
            elif btype in (2, 3, 6):
                frame = _packet_block(btype, body, order, interfaces)
                if frame is None:
                    self.counters["bad_interface"] += 1
                else:
                    t_ns, linktype, data, snapped = frame
                    if snapped:
                        self.counters["snapped"] += 1
                    if btype == 3:
                        t_ns = last_t
                    last_t = t_ns
                    yield t_ns, linktype, data
            else:
                self.counters["other_blocks"] += 1

    # -- protocol layers -------------------------------------------------------------------

    def udp_from_frame(self, linktype: int, data: bytes) -> tuple[int, int, bytes] | None:
        """(src_port, dst_port, payload) of a UDP datagram in a link-layer frame, or None."""
        ethertype: int | None
        if linktype == LINKTYPE_ETHERNET:
            if len(data) < 14:
                return self._skip("short_frame")
            ethertype, off = struct.unpack_from(">H", data, 12)[0], 14
            while ethertype in _VLAN_TYPES and len(data) >= off + 4:
                ethertype, off = struct.unpack_from(">H", data, off + 2)[0], off + 4
        elif linktype == LINKTYPE_LINUX_SLL:
            if len(data) < 16:
                return self._skip("short_frame")
            ethertype, off = struct.unpack_from(">H", data, 14)[0], 16
        elif linktype == LINKTYPE_LINUX_SLL2:
            if len(data) < 20:
                return self._skip("short_frame")
            ethertype, off = struct.unpack_from(">H", data, 0)[0], 20
        elif linktype in (LINKTYPE_NULL, LINKTYPE_LOOP):
            if len(data) < 4:
                return self._skip("short_frame")
            af = struct.unpack("<I", data[:4])[0]  # host byte order of the capturing machine
            if af > 0xFFFF:
                af = struct.unpack(">I", data[:4])[0]
            ethertype, off = (_ETH_IPV4 if af == 2 else _ETH_IPV6 if af in (10, 24, 28, 30)
                              else None), 4
        elif linktype in (LINKTYPE_RAW, LINKTYPE_IPV4, LINKTYPE_IPV6):
            ethertype, off = None, 0
            if data:
                version = data[0] >> 4
                ethertype = _ETH_IPV4 if version == 4 else _ETH_IPV6 if version == 6 else None
        else:
            return self._skip("unsupported_linktype")
        if ethertype == _ETH_IPV4:
            return self._ipv4(data[off:])
        if ethertype == _ETH_IPV6:
            return self._ipv6(data[off:])
        return self._skip("non_ip")

    def _skip(self, reason: str) -> tuple[int, int, bytes] | None:
        self.counters[reason] += 1
        return None

    def _ipv4(self, ip: bytes) -> tuple[int, int, bytes] | None:
        if len(ip) < 20 or ip[0] >> 4 != 4:
            return self._skip("bad_ip")
        ihl = (ip[0] & 0x0F) * 4
        total = struct.unpack_from(">H", ip, 2)[0]
        if ihl < 20 or total < ihl:
            return self._skip("bad_ip")
        if total > len(ip):
            return self._skip("ip_truncated")
        proto = ip[9]
        frag = struct.unpack_from(">H", ip, 6)[0]
        more, offset = bool(frag & 0x2000), (frag & 0x1FFF) * 8
        segment = ip[ihl:total]
        if more or offset:
            self.counters["ipv4_fragments"] += 1
            key = (ip[12:16], ip[16:20], struct.unpack_from(">H", ip, 4)[0], proto)
            entry = self._fragments.get(key)
            if entry is None:
                if len(self._fragments) >= _MAX_PENDING_FRAGMENTS:
                    self._fragments.popitem(last=False)
                    self.counters["fragments_dropped"] += 1
                entry = self._fragments[key] = _Reassembly()
            whole = entry.add(offset, segment, more)
            if whole is None:
                return None
            del self._fragments[key]
            self.counters["reassembled"] += 1
            segment = whole
        if proto != 17:
            return self._skip("non_udp")
        return self._udp(segment)

    def _ipv6(self, ip: bytes) -> tuple[int, int, bytes] | None:
        if len(ip) < 40 or ip[0] >> 4 != 6:
            return self._skip("bad_ip")
        plen = struct.unpack_from(">H", ip, 4)[0]
        nxt, off = ip[6], 40
        end = 40 + plen if plen else len(ip)
        if end > len(ip):
            return self._skip("ip_truncated")
        while nxt in _IPV6_EXT or nxt == 51:
            if off + 2 > end:
                return self._skip("bad_ip")
            step = (ip[off + 1] + 2) * 4 if nxt == 51 else (ip[off + 1] + 1) * 8
            nxt, off = ip[off], off + step
        if nxt == 44:
            return self._skip("ipv6_fragments")
        if nxt != 17:
            return self._skip("non_udp")
        return self._udp(ip[off:end])

    def _udp(self, seg: bytes) -> tuple[int, int, bytes] | None:
        if len(seg) < 8:
            return self._skip("bad_udp")
        sport, dport, length = struct.unpack_from(">HHH", seg, 0)
        if length == 0:  # IPv6 jumbogram: the IP layer gives the length
            length = len(seg)
        if length < 8:
            return self._skip("bad_udp")
        if length > len(seg):
            return self._skip("udp_truncated")
        return sport, dport, seg[8:length]


def _parse_idb(body: bytes, order: str) -> tuple[int, int, int, int]:
    """(linktype, timestamp units per second, offset seconds, snaplen) of an IDB."""
    linktype, _, snaplen = struct.unpack_from(order + "HHI", body, 0)
    units, offset_s = 1_000_000, 0
    pos = 8
    while pos + 4 <= len(body):
        code, length = struct.unpack_from(order + "HH", body, pos)
        value = body[pos + 4: pos + 4 + length]
        if code == 0:
            break
        if code == 9 and length >= 1:  # if_tsresol: 10^-v, or 2^-v when the top bit is set
            v = value[0]
            units = 2 ** (v & 0x7F) if v & 0x80 else 10 ** v
        elif code == 14 and length >= 8:  # if_tsoffset, seconds
            offset_s = struct.unpack(order + "q", value[:8])[0]
        pos += 4 + (length + 3) // 4 * 4
    return linktype, units, offset_s, snaplen


def _packet_block(btype: int, body: bytes, order: str,
                  interfaces: list[tuple[int, int, int, int]]
                  ) -> tuple[int, int, bytes, bool] | None:
    """(t_ns, linktype, data, snapped) of an EPB (6), SPB (3) or obsolete PB (2)."""
    if btype == 3:
        if not interfaces or len(body) < 4:
            return None
        orig = struct.unpack_from(order + "I", body, 0)[0]
        linktype, _, _, snaplen = interfaces[0]
        caplen = min(orig, snaplen or orig, len(body) - 4)
        return 0, linktype, body[4:4 + caplen], caplen < orig
    if len(body) < 20:
        return None
    if btype == 6:
        iface, hi, lo, caplen, orig = struct.unpack_from(order + "IIIII", body, 0)
    else:
        iface, _, hi, lo, caplen, orig = struct.unpack_from(order + "HHIIII", body, 0)
    if iface >= len(interfaces) or 20 + caplen > len(body):
        return None
    linktype, units, offset_s, _ = interfaces[iface]
    ticks = (hi << 32) | lo
    t_ns = (ticks * (1_000_000_000 // units) if 1_000_000_000 % units == 0
            else ticks * 1_000_000_000 // units) + offset_s * 1_000_000_000
    return t_ns, linktype, body[20:20 + caplen], caplen < orig


def read_udp(source: str | Path | BinaryIO, dst_port: int | None = None) -> Iterator[UdpPacket]:
    """The UDP datagrams of a capture file (path or binary file), optionally for one port."""
    if isinstance(source, (str, Path)):
        with open(source, "rb") as f:
            yield from read_udp(f, dst_port)
        return
    for pkt in PcapReader(source):
        if dst_port is None or pkt.dst_port == dst_port:
            yield pkt


def _ipv4_checksum(header: bytes) -> int:
    total = int(sum(struct.unpack(f">{len(header) // 2}H", header)))
    while total > 0xFFFF:
        total = (total & 0xFFFF) + (total >> 16)
    return ~total & 0xFFFF


def _ip_bytes(text: str) -> bytes:
    parts = [int(p) for p in text.split(".")]
    if len(parts) != 4 or not all(0 <= p <= 255 for p in parts):
        raise ValueError(f"{text!r} is not an IPv4 address")
    return bytes(parts)


def write_pcap(
    dest: str | Path | BinaryIO,
    packets: Iterable[tuple[int, int, int, bytes]],
    *,
    src_ip: str = "192.168.1.201",
    dst_ip: str = "255.255.255.255",
    nanosecond: bool = False,
) -> int:
    """Write (t_ns, src_port, dst_port, payload) datagrams as Ethernet/IPv4/UDP classic pcap.

    Returns the number of packets written. Timestamps keep µs (or ns with ``nanosecond``).
    """
    if isinstance(dest, (str, Path)):
        with open(dest, "wb") as f:
            return write_pcap(f, packets, src_ip=src_ip, dst_ip=dst_ip, nanosecond=nanosecond)
    src, dst = _ip_bytes(src_ip), _ip_bytes(dst_ip)
    dst_mac = b"\xff" * 6 if dst == b"\xff" * 4 else b"\x02\x00" + dst
    eth = dst_mac + b"\x02\x00" + src + struct.pack(">H", _ETH_IPV4)
    magic = PCAP_MAGIC_NS if nanosecond else PCAP_MAGIC_US
    dest.write(struct.pack("<IHHiIII", magic, 2, 4, 0, 0, 262144, LINKTYPE_ETHERNET))
    count = 0
    for ident, (t_ns, sport, dport, payload) in enumerate(packets):
        if len(payload) > 65507:
            raise ValueError(f"UDP payload of {len(payload)} bytes does not fit IPv4")
        udp = struct.pack(">HHHH", sport, dport, 8 + len(payload), 0) + bytes(payload)
        ip = struct.pack(">BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), ident & 0xFFFF, 0, 64, 17, 0,
                         src, dst)
        ip = ip[:10] + struct.pack(">H", _ipv4_checksum(ip)) + ip[12:]
        frame = eth + ip + udp
        sec, sub = divmod(int(t_ns), 1_000_000_000)
        if not nanosecond:
            sub //= 1000
        dest.write(struct.pack("<IIII", sec, sub, len(frame), len(frame)) + frame)
        count += 1
    return count
