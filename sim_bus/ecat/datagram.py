"""EtherCAT frames and datagrams (IEC 61158-4-12 / ETG.1000.4): encode, decode, walk in place.

An EtherCAT frame is an Ethernet II frame of ethertype :data:`ETHERTYPE` whose payload starts
with a 2-byte EtherCAT header (bits 0-10 length of the datagrams, bits 12-15 type, 1 =
datagrams) followed by datagrams, each::

    cmd u8 | idx u8 | adp u16 | ado u16 | len u11, r u3, c u1, m u1 | irq u16 | data | wkc u16

little-endian. ``m`` (bit 15 of the length word) says another datagram follows. Logical
commands (LRD/LWR/LRW) carry a 32-bit logical address in ``adp`` (low word) and ``ado`` (high
word). A subdevice processes the frame on the fly, changes data, ``adp`` (auto-increment
addressing) and ``wkc`` in place: :func:`walk` yields each datagram's offsets so the network
(:mod:`sim_bus.ecat.network`) works on the received buffer without copying it.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from enum import IntEnum

__all__ = [
    "Cmd",
    "Datagram",
    "DatagramError",
    "ETHERTYPE",
    "HEADER_SIZE",
    "decode",
    "encode",
    "walk",
]

ETHERTYPE = 0x88A4
ETH_HEADER_SIZE = 14
#: a datagram's header: cmd, idx, adp, ado, len/flags, irq
HEADER = struct.Struct("<BBHHHH")
HEADER_SIZE = HEADER.size
WKC = struct.Struct("<H")
ECAT_HEADER = struct.Struct("<H")
#: EtherCAT header type "EtherCAT datagrams"
TYPE_DATAGRAMS = 1
LEN_MASK = 0x07FF
MORE_BIT = 0x8000
CIRCULATING_BIT = 0x4000


class Cmd(IntEnum):
    """Datagram commands (ETG.1000.4 Table 12)."""

    NOP = 0
    APRD = 1
    APWR = 2
    APRW = 3
    FPRD = 4
    FPWR = 5
    FPRW = 6
    BRD = 7
    BWR = 8
    BRW = 9
    LRD = 10
    LWR = 11
    LRW = 12
    ARMW = 13
    FRMW = 14


class DatagramError(ValueError):
    """A frame that is not a well-formed sequence of EtherCAT datagrams."""


@dataclass
class Datagram:
    """One datagram as values (tests, tools); the network works on offsets (:func:`walk`)."""

    cmd: int
    idx: int
    adp: int
    ado: int
    data: bytes
    wkc: int = 0
    irq: int = 0
    circulating: bool = False

    @property
    def logical_address(self) -> int:
        return self.adp | (self.ado << 16)


def encode(datagrams: list[Datagram]) -> bytes:
    """The EtherCAT payload (EtherCAT header and datagrams, no Ethernet header)."""
    parts: list[bytes] = []
    for i, d in enumerate(datagrams):
        if len(d.data) > LEN_MASK:
            raise DatagramError(f"datagram {i}: {len(d.data)} data bytes (at most {LEN_MASK})")
        flags = len(d.data) | (MORE_BIT if i + 1 < len(datagrams) else 0)
        if d.circulating:
            flags |= CIRCULATING_BIT
        parts.append(HEADER.pack(d.cmd, d.idx, d.adp, d.ado, flags, d.irq))
        parts.append(bytes(d.data))
        parts.append(WKC.pack(d.wkc))
    body = b"".join(parts)
    return ECAT_HEADER.pack((len(body) & LEN_MASK) | (TYPE_DATAGRAMS << 12)) + body


def walk(buf: bytes | bytearray | memoryview, start: int = 0) -> Iterator[tuple[int, int, int]]:
    """``(header_offset, data_offset, data_length)`` of each datagram of the EtherCAT payload
    at ``buf[start:]``; raises :class:`DatagramError` on a malformed frame (before yielding a
    datagram that does not fit)."""
    if len(buf) - start < ECAT_HEADER.size:
        raise DatagramError("shorter than the EtherCAT header")
    (word,) = ECAT_HEADER.unpack_from(buf, start)
    if word >> 12 != TYPE_DATAGRAMS:
        raise DatagramError(f"EtherCAT header type {word >> 12}, not datagrams")
    end = start + ECAT_HEADER.size + (word & LEN_MASK)
    if end > len(buf):
        raise DatagramError(f"EtherCAT header says {word & LEN_MASK} bytes, frame has fewer")
    off = start + ECAT_HEADER.size
    while True:
        if off + HEADER_SIZE + WKC.size > end:
            raise DatagramError(f"datagram at {off} does not fit the frame")
        flags = buf[off + 6] | (buf[off + 7] << 8)
        n = flags & LEN_MASK
        data = off + HEADER_SIZE
        if data + n + WKC.size > end:
            raise DatagramError(f"datagram at {off}: {n} data bytes do not fit the frame")
        yield off, data, n
        off = data + n + WKC.size
        if not flags & MORE_BIT:
            return


def decode(payload: bytes | bytearray | memoryview) -> list[Datagram]:
    """The datagrams of an EtherCAT payload (EtherCAT header first)."""
    out = []
    for off, data, n in walk(payload):
        cmd, idx, adp, ado, flags, irq = HEADER.unpack_from(payload, off)
        (wkc,) = WKC.unpack_from(payload, data + n)
        out.append(
            Datagram(
                cmd,
                idx,
                adp,
                ado,
                bytes(payload[data : data + n]),
                wkc,
                irq,
                bool(flags & CIRCULATING_BIT),
            )
        )
    return out
