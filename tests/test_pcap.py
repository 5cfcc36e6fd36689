"""edge.pcap: classic pcap and pcapng readers, link layers, fragments, truncation, writer.

The pcapng and odd-link-type captures are built byte by byte here with struct, so the reader
is checked against the file formats, not against our own writer.
"""

from __future__ import annotations

import io
import itertools
import struct

import pytest

from edge.errors import DecodeError
from edge.pcap import PcapReader, UdpPacket, read_udp, write_pcap

XT32_PCAP = "hesai/nebula_xt32_dual/xt32_dual_4scans.pcap"


# -- frame builders -----------------------------------------------------------------------

def checksum(header: bytes) -> int:
    total = sum(struct.unpack(f">{len(header) // 2}H", header))
    while total >> 16:
        total = (total & 0xFFFF) + (total >> 16)
    return ~total & 0xFFFF


def udp(sport: int, dport: int, payload: bytes) -> bytes:
    return struct.pack(">HHHH", sport, dport, 8 + len(payload), 0) + payload


def ipv4(segment: bytes, proto: int = 17, ident: int = 7, offset: int = 0,
         more: bool = False) -> bytes:
    frag = (0x2000 if more else 0) | (offset // 8)
    head = struct.pack(">BBHHHBBH4s4s", 0x45, 0, 20 + len(segment), ident, frag, 64, proto, 0,
                       bytes([10, 0, 0, 1]), bytes([10, 0, 0, 2]))
    head = head[:10] + struct.pack(">H", checksum(head)) + head[12:]
    return head + segment


def ipv6(segment: bytes, nxt: int = 17, hop_by_hop: bool = False) -> bytes:
    if hop_by_hop:  # 8-byte hop-by-hop header (PadN option) in front of the segment
        segment = bytes([nxt, 0, 1, 4, 0, 0, 0, 0]) + segment
        nxt = 0
    return (struct.pack(">IHBB", 6 << 28, len(segment), nxt, 64)
            + bytes(15) + b"\x01" + bytes(15) + b"\x02" + segment)


def ether(ip: bytes, ethertype: int = 0x0800, vlans: tuple[int, ...] = ()) -> bytes:
    head = b"\xff" * 6 + b"\x02\x00\x00\x00\x00\x01"
    for tag in vlans:
        head += struct.pack(">HH", 0x8100, tag)
    return head + struct.pack(">H", ethertype) + ip


def sll(ip: bytes, ethertype: int = 0x0800) -> bytes:
    return struct.pack(">HHH8sH", 0, 1, 6, b"\x02\x00\x00\x00\x00\x01", ethertype) + ip


def sll2(ip: bytes, ethertype: int = 0x86DD) -> bytes:
    return struct.pack(">HHIHBB8s", ethertype, 0, 2, 1, 0, 6, b"\x02" + bytes(7)) + ip


def classic(records: list[tuple[int, int, bytes]], linktype: int = 1, order: str = "<",
            ns: bool = False, orig_extra: int = 0) -> bytes:
    """A classic pcap: records are (seconds, fraction, frame)."""
    magic = 0xA1B23C4D if ns else 0xA1B2C3D4
    out = struct.pack(order + "IHHiIII", magic, 2, 4, 0, 0, 65535, linktype)
    for sec, frac, frame in records:
        out += struct.pack(order + "IIII", sec, frac, len(frame), len(frame) + orig_extra) + frame
    return out


def block(btype: int, body: bytes, order: str = "<") -> bytes:
    body += bytes(-len(body) % 4)
    n = 12 + len(body)
    return struct.pack(order + "II", btype, n) + body + struct.pack(order + "I", n)


def shb(order: str = "<") -> bytes:
    return block(0x0A0D0D0A, struct.pack(order + "IHHq", 0x1A2B3C4D, 1, 0, -1), order)


def option(code: int, value: bytes, order: str = "<") -> bytes:
    return struct.pack(order + "HH", code, len(value)) + value + bytes(-len(value) % 4)


def idb(linktype: int, options: bytes = b"", order: str = "<") -> bytes:
    opts = options + (struct.pack(order + "HH", 0, 0) if options else b"")
    return block(1, struct.pack(order + "HHI", linktype, 0, 0) + opts, order)


def epb(iface: int, ticks: int, frame: bytes, order: str = "<") -> bytes:
    head = struct.pack(order + "IIIII", iface, ticks >> 32, ticks & 0xFFFFFFFF, len(frame),
                       len(frame))
    return block(6, head + frame, order)


def spb(frame: bytes, order: str = "<") -> bytes:
    return block(3, struct.pack(order + "I", len(frame)) + frame, order)


def read(data: bytes) -> tuple[list[UdpPacket], PcapReader]:
    reader = PcapReader(io.BytesIO(data))
    return list(reader), reader


# -- the real capture ---------------------------------------------------------------------

def test_real_xt32_capture(recordings):
    raw = (recordings / XT32_PCAP).read_bytes()
    packets, reader = read(raw)
    assert reader.format == "pcap"
    assert len(packets) == 2000
    assert {len(p.payload) for p in packets} == {1080}
    assert {(p.src_port, p.dst_port) for p in packets} == {(10000, 2368)}
    sec, usec = struct.unpack_from("<II", raw, 24)
    assert packets[0].t_ns == sec * 10**9 + usec * 1000
    assert all(b.t_ns >= a.t_ns for a, b in itertools.pairwise(packets))
    # The payload is the bytes after the 42-byte Ethernet/IPv4/UDP headers of record 0.
    assert packets[0].payload == raw[24 + 16 + 42: 24 + 16 + 42 + 1080]
    assert packets[0].payload[:4] == b"\xee\xff\x06\x01"
    assert not reader.counters


def test_real_capture_truncated_mid_record(recordings):
    raw = (recordings / XT32_PCAP).read_bytes()
    packets, reader = read(raw[:-500])
    assert len(packets) == 1999
    assert reader.counters["truncated"] == 1
    packets, reader = read(raw[:24 + 16 + 42 + 1080 + 8])  # one record + half a record header
    assert len(packets) == 1
    assert reader.counters["truncated"] == 1


def test_read_udp_filters_port(recordings, tmp_path):
    path = tmp_path / "mixed.pcap"
    write_pcap(path, [(1, 10000, 2368, b"a"), (2, 10000, 10110, b"gps"), (3, 5, 2368, b"b")])
    assert [p.payload for p in read_udp(path, dst_port=2368)] == [b"a", b"b"]
    assert len(list(read_udp(path))) == 3


# -- writer -------------------------------------------------------------------------------

@pytest.mark.parametrize("nanosecond", [False, True])
def test_write_pcap_round_trip(tmp_path, nanosecond):
    sent = [(1_700_000_000_123_456_789, 10000, 2368, bytes(range(256)) * 4),
            (1_700_000_000_223_456_000, 10000, 10110, b""),
            (1_700_000_001_000_000_001, 1, 65535, b"x" * 1500)]
    path = tmp_path / "w.pcap"
    assert write_pcap(path, sent, nanosecond=nanosecond) == 3
    got = list(read_udp(path))
    for (t, sp, dp, pl), p in zip(sent, got, strict=True):
        assert (p.src_port, p.dst_port, p.payload) == (sp, dp, pl)
        assert p.t_ns == (t if nanosecond else t // 1000 * 1000)
    raw = path.read_bytes()
    ip_header = raw[24 + 16 + 14: 24 + 16 + 34]
    assert checksum(ip_header) == 0  # a valid IPv4 header checksum sums to 0xFFFF
    assert ip_header[12:20] == bytes([192, 168, 1, 201, 255, 255, 255, 255])


def test_write_pcap_to_file_object():
    buf = io.BytesIO()
    write_pcap(buf, [(5_000_000_000, 1, 2, b"hi")], src_ip="127.0.0.1", dst_ip="127.0.0.2")
    packets, _ = read(buf.getvalue())
    assert packets == [UdpPacket(5_000_000_000, 1, 2, b"hi")]


# -- classic pcap variants and link layers --------------------------------------------------

@pytest.mark.parametrize("order", ["<", ">"])
@pytest.mark.parametrize("ns", [False, True])
def test_classic_byte_orders_and_resolutions(order, ns):
    frame = ether(ipv4(udp(1, 2, b"payload")))
    data = classic([(100, 250, frame), (101, 999, frame)], order=order, ns=ns)
    packets, reader = read(data)
    scale = 1 if ns else 1000
    assert [p.t_ns for p in packets] == [100 * 10**9 + 250 * scale, 101 * 10**9 + 999 * scale]
    assert all(p.payload == b"payload" for p in packets)
    assert not reader.counters


@pytest.mark.parametrize(("linktype", "frame"), [
    (101, ipv4(udp(3, 4, b"raw4"))),
    (101, ipv6(udp(3, 4, b"raw4"))),
    (228, ipv4(udp(3, 4, b"raw4"))),
    (229, ipv6(udp(3, 4, b"raw4"), hop_by_hop=True)),
    (113, sll(ipv4(udp(3, 4, b"raw4")))),
    (276, sll2(ipv6(udp(3, 4, b"raw4")))),
    (0, struct.pack("<I", 2) + ipv4(udp(3, 4, b"raw4"))),
    (0, struct.pack("<I", 30) + ipv6(udp(3, 4, b"raw4"))),
    (108, struct.pack(">I", 2) + ipv4(udp(3, 4, b"raw4"))),
    (1, ether(ipv4(udp(3, 4, b"raw4")), vlans=(5, 6))),
    (1, ether(ipv6(udp(3, 4, b"raw4")), ethertype=0x86DD, vlans=(7,))),
])
def test_link_layers(linktype, frame):
    packets, reader = read(classic([(1, 0, frame)], linktype=linktype))
    assert packets == [UdpPacket(10**9, 3, 4, b"raw4")]
    assert not reader.counters


def test_ethernet_padding_and_trailer_are_trimmed():
    frame = ether(ipv4(udp(9, 10, b"abcd")))
    frame += bytes(60 - len(frame)) + b"\xde\xad\xbe\xef"  # minimum-size padding + FCS
    packets, _ = read(classic([(0, 0, frame)]))
    assert packets[0].payload == b"abcd"


def test_non_udp_and_unknown_are_counted():
    frames = [ether(ipv4(b"\x00" * 20, proto=6)),  # TCP
              ether(b"\x00" * 28, ethertype=0x0806),  # ARP
              ether(ipv6(b"\x00" * 20, nxt=58), ethertype=0x86DD),  # ICMPv6
              b"\x01\x02",  # runt
              ether(ipv4(udp(1, 2, b"ok")))]
    packets, reader = read(classic([(0, 0, f) for f in frames]))
    assert [p.payload for p in packets] == [b"ok"]
    assert reader.counters == {"non_udp": 2, "non_ip": 1, "short_frame": 1}
    _, reader = read(classic([(0, 0, b"\x00" * 30)], linktype=147))
    assert reader.counters == {"unsupported_linktype": 1}


def test_snapped_datagram_is_skipped():
    frame = ether(ipv4(udp(1, 2, b"z" * 100)))
    packets, reader = read(classic([(0, 0, frame[:80])], orig_extra=len(frame) - 80))
    assert packets == []
    assert reader.counters["ip_truncated"] == 1


# -- IPv4 fragments -----------------------------------------------------------------------

def fragments(payload: bytes, sizes: list[int], ident: int) -> list[bytes]:
    segment = udp(10000, 2368, payload)
    out, pos = [], 0
    for i, size in enumerate(sizes):
        chunk = segment[pos:pos + size]
        out.append(ether(ipv4(chunk, ident=ident, offset=pos, more=i < len(sizes) - 1)))
        pos += size
    assert pos == len(segment)
    return out


def test_ipv4_fragments_are_reassembled_in_any_order():
    payload = bytes(range(256)) * 12  # 3072 bytes + 8 UDP header
    frags = fragments(payload, [1480, 1480, 120], ident=99)
    other = fragments(b"second", [8, 6], ident=100)
    order = [frags[2], other[0], frags[0], other[1], frags[1]]
    packets, reader = read(classic([(i, 0, f) for i, f in enumerate(order)]))
    assert [p.payload for p in packets] == [b"second", payload]
    assert packets[1].t_ns == 4 * 10**9  # the time of the fragment that completed it
    assert reader.counters["reassembled"] == 2


def test_incomplete_fragments_yield_nothing():
    frags = fragments(b"q" * 2000, [1480, 528], ident=5)
    packets, reader = read(classic([(0, 0, frags[0])]))
    assert packets == []
    assert reader.counters["ipv4_fragments"] == 1


# -- pcapng -------------------------------------------------------------------------------

def test_pcapng_sections_interfaces_and_blocks():
    le = (shb("<")
          + idb(1, option(9, b"\x09"))  # Ethernet, ns resolution
          + idb(276)  # SLL2, default µs
          + epb(0, 1_600_000_000_123_456_789, ether(ipv4(udp(10000, 2368, b"one")), vlans=(3,)))
          + block(0x00000BAD, b"custom block, skipped")
          + epb(1, 1_600_000_001_000_002, sll2(ipv6(udp(1, 2, b"two"), hop_by_hop=True)))
          + spb(ether(ipv4(udp(5, 6, b"three"))))
          + epb(0, 5, ether(ipv4(b"\x00" * 20, proto=6))))
    be = (shb(">")
          + idb(101, option(9, bytes([0x80 | 10]), ">") + option(14, struct.pack(">q", 100), ">"),
                ">")
          + epb(0, 1024 * 5 + 512, ipv4(udp(7, 8, b"four")), ">"))
    packets, reader = read(le + be)
    assert reader.format == "pcapng"
    assert [(p.src_port, p.dst_port, p.payload) for p in packets] == [
        (10000, 2368, b"one"), (1, 2, b"two"), (5, 6, b"three"), (7, 8, b"four")]
    assert packets[0].t_ns == 1_600_000_000_123_456_789
    assert packets[1].t_ns == 1_600_000_001_000_002_000
    assert packets[2].t_ns == packets[1].t_ns  # a simple packet block carries no time
    assert packets[3].t_ns == 105_500_000_000  # 2^-10 s ticks + 100 s offset
    assert reader.counters == {"other_blocks": 1, "non_udp": 1}


def test_pcapng_truncated_block_stops_cleanly():
    data = (shb() + idb(1) + epb(0, 1, ether(ipv4(udp(1, 2, b"a"))))
            + epb(0, 2, ether(ipv4(udp(1, 2, b"b")))))
    packets, reader = read(data[:-10])
    assert [p.payload for p in packets] == [b"a"]
    assert reader.counters["truncated"] == 1


def test_pcapng_packet_for_unknown_interface_is_counted():
    packets, reader = read(shb() + epb(3, 1, ether(ipv4(udp(1, 2, b"a")))))
    assert packets == []
    assert reader.counters["bad_interface"] == 1


# -- not a capture ------------------------------------------------------------------------

@pytest.mark.parametrize("data", [b"", b"\x00\x01", b"GIF89a not a capture", b"\xd4\xc3\xb2"])
def test_bad_magic_raises_decode_error(data):
    with pytest.raises(DecodeError):
        PcapReader(io.BytesIO(data))


def test_pcapng_bad_byte_order_magic_raises():
    bad = struct.pack("<III", 0x0A0D0D0A, 28, 0x12345678) + bytes(16)
    with pytest.raises(DecodeError):
        read(bad)


def test_header_only_file_is_truncated_not_an_error():
    packets, reader = read(classic([])[:10])
    assert packets == []
    assert reader.counters["truncated"] == 1
