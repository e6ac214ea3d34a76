"""PDO codecs for the hot path, compiled once from ``canopen``'s PDO maps.

``canopen`` knows a PDO's layout (:class:`canopen.pdo.base.PdoMap`: the mapped variables with
their bit offsets, lengths and CiA 301 data types, read from the device by SDO or from its
EDS), but decoding a frame through it costs a callback, a ``bytearray`` copy and a struct
lookup per variable. :func:`compile_pdo` turns a map into one precompiled
:class:`struct.Struct` over the whole frame (pad bytes for gaps, little-endian as CiA 301
says): one ``unpack`` per frame, no ``canopen`` object touched. The codec refuses a frame whose
length is not the map's (CANopen has no CRC in a PDO: the length is one of the few checks it
has). ``tests/cia402`` proves the compiled decoding equal to ``canopen``'s own
(``PdoVariable.raw`` after ``PdoMap.on_message``) for every mapping the profile writes, and
holds golden byte tables.

Only byte-aligned variables of the standard integer and float sizes are compiled (the mappings
of CiA 402 drives are); anything else is refused at start-up (:class:`PdoLayoutError`), never
decoded wrongly.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

__all__ = ["PdoCodec", "PdoLayoutError", "compile_pdo", "compile_layout"]

#: CiA 301 data type -> struct code (``canopen.objectdictionary.datatypes`` values)
_STRUCT_CODE: dict[int, str] = {
    0x01: "?",  # BOOLEAN (8 bits when byte-aligned)
    0x02: "b",  # INTEGER8
    0x03: "h",  # INTEGER16
    0x04: "i",  # INTEGER32
    0x05: "B",  # UNSIGNED8
    0x06: "H",  # UNSIGNED16
    0x07: "I",  # UNSIGNED32
    0x08: "f",  # REAL32
    0x11: "d",  # REAL64
    0x15: "q",  # INTEGER64
    0x1B: "Q",  # UNSIGNED64
}


class PdoLayoutError(ValueError):
    """A PDO mapping the compiled codecs cannot decode exactly (said at start-up)."""


@dataclass(frozen=True)
class PdoCodec:
    """One PDO's layout: its COB-ID, its exact length and one struct over its bytes.

    ``names`` are ``0xIIII:SS`` of the mapped objects, in frame order (``unpack`` returns
    their raw values in this order).
    """

    cob_id: int
    length: int
    names: tuple[str, ...]
    objects: tuple[tuple[int, int], ...]
    struct: struct.Struct

    def decode(self, data: bytes | bytearray) -> tuple[Any, ...] | None:
        """The mapped raw values, or None when the length is not the map's."""
        if len(data) != self.length:
            return None
        return self.struct.unpack(data)

    def encode(self, *values: Any) -> bytes:
        """The frame carrying ``values`` (the simulated devices' and the daemon's RPDO side)."""
        return self.struct.pack(*values)


def compile_layout(cob_id: int, entries: list[tuple[int, int, int, int, int]]) -> PdoCodec:
    """A codec from ``(index, subindex, bit offset, bit length, CiA 301 data type)`` rows."""
    fmt = "<"
    pos = 0
    names: list[str] = []
    objects: list[tuple[int, int]] = []
    for index, subindex, offset, length, data_type in sorted(entries, key=lambda e: e[2]):
        name = f"0x{index:04X}:{subindex:02X}"
        if length == 0:
            continue  # a dummy entry of a fixed-length mapping array
        if offset % 8 or length % 8:
            raise PdoLayoutError(f"{name}: not byte-aligned (offset {offset}, {length} bits)")
        code = _STRUCT_CODE.get(data_type)
        if code is None or struct.calcsize("<" + code) * 8 != length:
            raise PdoLayoutError(f"{name}: data type 0x{data_type:02X} of {length} bits")
        if offset < pos * 8:
            raise PdoLayoutError(f"{name}: overlaps the previous object")
        gap = offset // 8 - pos
        if gap:
            fmt += f"{gap}x"
        fmt += code
        pos = offset // 8 + length // 8
        names.append(name)
        objects.append((index, subindex))
    if pos > 8:
        raise PdoLayoutError(f"PDO 0x{cob_id:03X}: {pos} bytes, a classical CAN frame has 8")
    s = struct.Struct(fmt)
    return PdoCodec(cob_id, s.size, tuple(names), tuple(objects), s)


def compile_pdo(pdo_map: Any) -> PdoCodec:
    """A codec from a ``canopen`` PdoMap (its ``cob_id`` and mapped variables)."""
    if pdo_map.cob_id is None:
        raise PdoLayoutError(f"{pdo_map!r} has no COB-ID")
    entries = []
    for var in pdo_map.map:
        if var.length == 0:
            continue
        entries.append((var.index, var.subindex, var.offset, var.length, var.od.data_type))
    return compile_layout(int(pdo_map.cob_id) & 0x7FF, entries)
