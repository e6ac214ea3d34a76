"""One simulated EtherCAT subdevice controller (ESC) and the CoE application layer behind it.

:class:`Esc` is what a real master reaches through the datagrams (ETG.1000.4/.6, the Beckhoff
ESC register description): 64 KiB of ESC memory (registers 0x0000-0x0FFF, process RAM from
0x1000), with the side effects a master relies on:

* station address 0x0010 (FPxx addressing), alias 0x0012;
* the SII EEPROM through 0x0500-0x050F (control/status, address, 8 data bytes; read command
  only): :func:`build_sii` lays out identity (vendor, product, revision, serial), the standard
  mailbox, the mailbox protocols and the categories strings, general, FMMU, SM, TxPDO, RxPDO;
* the AL state machine: AL control 0x0120 → AL status 0x0130 and AL status code 0x0134, with
  the checks a subdevice makes (mailbox SMs before PRE-OP, process-data SM lengths equal to the
  PDO mapping before SAFE-OP) and the error indication that only an acknowledge clears;
* SyncManagers 0x0800 + 8n: the mailbox SMs in 1-buffer mode (SM0 master → subdevice, SM1
  back: status bit 3 "mailbox full", a write to a full SM0 and a read of an empty SM1 are not
  counted, the repeat request/ack of 0x080E/0x080F), the process-data SMs buffered;
* FMMUs 0x0600 + 16n: logical → physical mapping for LRD/LWR/LRW (:meth:`Esc.logical`),
  inputs read from SAFE-OP on, outputs taken only in OP;
* the CoE mailbox (:class:`ObjectDictionary` behind :meth:`Esc._coe`): SDO upload and download,
  expedited, normal, segmented, and complete access as SOEM expects it (subindex 0 padded to
  16 bits), aborts with CiA 301 codes, emergencies queued in SM1.

The application (a drive or the DAQ, :mod:`sim_bus.ecat.network`) exchanges process data
through the object dictionary: :meth:`Esc.outputs_to_od` after a frame, :meth:`Esc.od_to_inputs`
once the application has updated its inputs.
"""

from __future__ import annotations

import struct
from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

from sim_bus.ecat.datagram import Cmd

__all__ = [
    "AlState",
    "Entry",
    "Esc",
    "Identity",
    "ObjectDictionary",
    "build_sii",
]

MEM_SIZE = 0x10000

REG_STADR = 0x0010
REG_ALIAS = 0x0012
REG_DLSTAT = 0x0110
REG_ALCTL = 0x0120
REG_ALSTAT = 0x0130
REG_ALSTATCODE = 0x0134
REG_PDICTL = 0x0140
REG_EEPCFG = 0x0500
REG_EEPCTL = 0x0502
REG_EEPADR = 0x0504
REG_EEPDAT = 0x0508
REG_FMMU0 = 0x0600
REG_SM0 = 0x0800

EEP_CMD_MASK = 0x0700
EEP_CMD_READ = 0x0100
#: EEPROM status: 8-byte reads supported (bit 6), never busy, no error
EEP_STATUS = 0x0040

MBX_START = 0x1000
MBX_SIZE = 0x80
PD_OUT_START = 0x1100  # SM2, outputs (master → subdevice)
PD_IN_START = 0x1180  # SM3, inputs

#: SII categories (ETG.2010)
SII_STRINGS = 10
SII_GENERAL = 30
SII_FMMU = 40
SII_SM = 41
SII_TXPDO = 50
SII_RXPDO = 51
SII_END = 0xFFFF
#: mailbox protocols word 0x001C: CoE
MBX_PROTO_COE = 0x0004
#: general category CoE details: SDO, PDO assign, PDO config, complete access
COE_DETAILS = 0x01 | 0x04 | 0x08 | 0x20

MBX_TYPE_ERR = 0x00
MBX_TYPE_COE = 0x03
COE_EMERGENCY = 0x1
COE_SDO_REQ = 0x2
COE_SDO_RES = 0x3

ABORT_TOGGLE = 0x05030000
ABORT_COMMAND = 0x05040001
ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_LENGTH = 0x06070010
ABORT_NO_SUBINDEX = 0x06090011
ABORT_STATE = 0x08000022


class AlState(IntEnum):
    """AL states (AL status 0x0130 bits 0-3), bit 4 the error indication."""

    INIT = 1
    PRE_OP = 2
    BOOT = 3
    SAFE_OP = 4
    OP = 8
    ERROR = 0x10
    ACK = 0x10


#: AL status codes this emulator sets (ETG.1000.6 Table 11)
AL_INVALID_STATE_CHANGE = 0x0011
AL_UNKNOWN_STATE = 0x0012
AL_INVALID_MAILBOX_CONFIG = 0x0016
AL_INVALID_OUTPUT_CONFIG = 0x001D
AL_INVALID_INPUT_CONFIG = 0x001E
AL_SYNC_ERROR = 0x001A
AL_SM_WATCHDOG = 0x001B

#: (from, to) transitions a subdevice accepts (BOOT not supported)
_TRANSITIONS = {
    (AlState.INIT, AlState.PRE_OP),
    (AlState.PRE_OP, AlState.SAFE_OP),
    (AlState.SAFE_OP, AlState.OP),
    (AlState.OP, AlState.SAFE_OP),
    (AlState.OP, AlState.PRE_OP),
    (AlState.SAFE_OP, AlState.PRE_OP),
}

# CoE data types (ETG.1000.6 Table 64) by struct format
_DTYPE = {"?": 0x01, "b": 0x02, "h": 0x03, "i": 0x04, "B": 0x05, "H": 0x06, "I": 0x07, "f": 0x08}


@dataclass
class Entry:
    """One object dictionary entry: a struct format (``"s"`` for a string) and its value."""

    fmt: str
    value: Any
    writable: bool = False

    def pack(self) -> bytes:
        if self.fmt == "s":
            return bytes(self.value)
        return struct.pack("<" + self.fmt, self.value)

    @property
    def bits(self) -> int:
        return 8 * len(self.pack())

    @property
    def dtype(self) -> int:
        return 0x09 if self.fmt == "s" else _DTYPE[self.fmt]


class ObjectDictionary:
    """Index → subindex → :class:`Entry`; an object with subindex 0 and others is a record or
    array whose subindex 0 holds the number of subindices in use."""

    def __init__(self) -> None:
        self.objects: dict[int, dict[int, Entry]] = {}

    def add(self, index: int, sub: int, fmt: str, value: Any, writable: bool = False) -> Entry:
        e = Entry(fmt, value, writable)
        self.objects.setdefault(index, {})[sub] = e
        return e

    def add_array(
        self,
        index: int,
        fmt: str,
        values: list[Any],
        writable: bool = False,
        capacity: int | None = None,
    ) -> None:
        """A record/array: subindex 0 (UNSIGNED8) = len(values), subindices 1.. the values
        (room for ``capacity`` of them)."""
        self.add(index, 0, "B", len(values), writable)
        cap = len(values) if capacity is None else capacity
        for k in range(cap):
            self.add(index, k + 1, fmt, values[k] if k < len(values) else 0, writable)

    def entry(self, index: int, sub: int) -> Entry | int:
        """The entry, or the SDO abort code saying why there is none."""
        obj = self.objects.get(index)
        if obj is None:
            return ABORT_NO_OBJECT
        e = obj.get(sub)
        return ABORT_NO_SUBINDEX if e is None else e

    def get(self, index: int, sub: int) -> Any:
        e = self.objects[index][sub]
        return e.value

    def set(self, index: int, sub: int, value: Any) -> None:
        self.objects[index][sub].value = value

    def complete(self, index: int, sub: int) -> bytes | int:
        """Complete-access upload data from ``sub`` (0 or 1): subindex 0 padded to 16 bits,
        then subindices 1..n (n = subindex 0's value)."""
        obj = self.objects.get(index)
        if obj is None:
            return ABORT_NO_OBJECT
        if 0 not in obj:
            return ABORT_NO_SUBINDEX
        n = int(obj[0].value)
        parts = [bytes([n, 0])] if sub == 0 else []
        parts.extend(obj[k].pack() for k in range(1, n + 1) if k in obj)
        return b"".join(parts)

    def write_complete(self, index: int, sub: int, data: bytes) -> int:
        """Complete-access download; 0 or the abort code."""
        obj = self.objects.get(index)
        if obj is None:
            return ABORT_NO_OBJECT
        if 0 not in obj:
            return ABORT_NO_SUBINDEX
        off = 0
        if sub == 0:
            if len(data) < 2:
                return ABORT_LENGTH
            n = data[0]
            off = 2
        else:
            n = int(obj[0].value)
        for k in range(1, n + 1):
            e = obj.get(k)
            if e is None:
                return ABORT_NO_SUBINDEX
            size = len(e.pack())
            if off + size > len(data):
                return ABORT_LENGTH
            if not e.writable:
                return ABORT_READ_ONLY
            (e.value,) = struct.unpack_from("<" + e.fmt, data, off)
            off += size
        if sub == 0:
            obj[0].value = n
        return 0


@dataclass(frozen=True)
class Identity:
    """What the SII and object 0x1018 say about a subdevice."""

    vendor_id: int
    product_code: int
    revision: int
    serial: int
    name: str


def _category(kind: int, data: bytes) -> bytes:
    if len(data) % 2:
        data += b"\x00"
    return struct.pack("<HH", kind, len(data) // 2) + data


def build_sii(
    ident: Identity,
    txpdos: list[tuple[int, list[tuple[int, int, int, int]]]],
    rxpdos: list[tuple[int, list[tuple[int, int, int, int]]]],
) -> bytes:
    """The SII EEPROM image (ETG.2010): header words 0x00-0x3F, then the categories.

    ``txpdos``/``rxpdos``: ``(pdo index, [(entry index, subindex, data type, bits), ...])``;
    the TxPDOs go to SM3, the RxPDOs to SM2.
    """
    head = bytearray(128)
    struct.pack_into("<H", head, 0x00, 0x0C08)  # PDI control: EtherCAT SPI-like
    struct.pack_into(
        "<IIII",
        head,
        0x08 * 2,
        ident.vendor_id,
        ident.product_code,
        ident.revision,
        ident.serial,
    )
    struct.pack_into("<HHHH", head, 0x18 * 2, MBX_START, MBX_SIZE, MBX_START + MBX_SIZE, MBX_SIZE)
    struct.pack_into("<H", head, 0x1C * 2, MBX_PROTO_COE)
    struct.pack_into("<HH", head, 0x3E * 2, 1, 1)  # size (KiBit - 1), version 1
    name = ident.name.encode("ascii")
    strings = bytes([1, len(name)]) + name
    general = bytearray(32)
    general[3] = 1  # name: string 1
    general[5] = COE_DETAILS
    general[11] = 0  # LRW allowed
    sms = struct.pack("<HHBBBB", MBX_START, MBX_SIZE, 0x26, 0, 1, 0)
    sms += struct.pack("<HHBBBB", MBX_START + MBX_SIZE, MBX_SIZE, 0x22, 0, 1, 0)
    out_bytes = sum(b for _, es in rxpdos for *_, b in es) // 8
    in_bytes = sum(b for _, es in txpdos for *_, b in es) // 8
    sms += struct.pack("<HHBBBB", PD_OUT_START, out_bytes, 0x64, 0, 1 if out_bytes else 0, 0)
    sms += struct.pack("<HHBBBB", PD_IN_START, in_bytes, 0x20, 0, 1 if in_bytes else 0, 0)
    fmmu = bytes([1, 2, 3, 0xFF])  # outputs, inputs, SM status, unused

    def pdo_cat(pdos: list[tuple[int, list[tuple[int, int, int, int]]]], sm: int) -> bytes:
        out = b""
        for pdo_index, entries in pdos:
            out += struct.pack("<HBBBBH", pdo_index, len(entries), sm, 0, 0, 0)
            for index, sub, dtype, bits in entries:
                out += struct.pack("<HBBBBH", index, sub, 0, dtype, bits, 0)
        return out

    cats = _category(SII_STRINGS, strings) + _category(SII_GENERAL, bytes(general))
    cats += _category(SII_FMMU, fmmu) + _category(SII_SM, sms)
    if txpdos:
        cats += _category(SII_TXPDO, pdo_cat(txpdos, 3))
    if rxpdos:
        cats += _category(SII_RXPDO, pdo_cat(rxpdos, 2))
    return bytes(head) + cats + struct.pack("<H", SII_END) + b"\xff" * 16


@dataclass
class _Mapped:
    """One mapped object of a process-data SM: its entry and its byte offset in the buffer."""

    entry: Entry
    offset: int
    st: struct.Struct = field(init=False)

    def __post_init__(self) -> None:
        self.st = struct.Struct("<" + self.entry.fmt)


class Esc:
    """One subdevice: ESC memory and registers, SII, AL state machine, SMs, FMMUs, CoE."""

    def __init__(
        self, ident: Identity, od: ObjectDictionary, sii: bytes, *, last: bool = False
    ) -> None:
        self.ident = ident
        self.od = od
        self.sii = sii
        mem = self.mem = bytearray(MEM_SIZE)
        mem[0x0000] = 0x11  # type
        mem[0x0001] = 0x01  # revision
        mem[0x0004] = 8  # FMMUs
        mem[0x0005] = 8  # SMs
        mem[0x0006] = 8  # process RAM, KiB
        mem[0x0007] = 0x0F  # port descriptor: ports 0 and 1 MII
        struct.pack_into("<H", mem, 0x0008, 0x0000)  # features: no DC
        # DL status: PDI operational; port 0 link and communication; port 1 the same unless
        # this is the end of the line (loop closed there).
        struct.pack_into("<H", mem, REG_DLSTAT, 0x0211 | (0x0400 if last else 0x0820))
        struct.pack_into("<H", mem, REG_PDICTL, 0x0005)
        struct.pack_into("<H", mem, REG_EEPCTL, EEP_STATUS)
        self.al_state = AlState.INIT
        self.al_error = False
        self.al_code = 0
        self._set_al(AlState.INIT, False, 0)
        self._sm_full = [False] * 8
        self._mbx_queue: deque[bytes] = deque()
        self._mbx_last = b""
        self._mbx_cnt = 0
        self._mbx_in_pending = False
        self._seg_upload: tuple[int, int, bytes, int] | None = None  # index, sub, rest, toggle
        self._seg_download: tuple[int, int, bool, bytearray, int] | None = None
        self._out_map: list[_Mapped] = []
        self._in_map: list[_Mapped] = []
        self.outputs_fresh = False  #: an LWR/LRW wrote the outputs since the last frame end
        self.drop_logical = False  #: fault injection: ignore logical datagrams (no WKC)
        self.emcy_sent = 0

    # ------------------------------------------------------------------ AL state machine

    def _set_al(self, state: AlState, error: bool, code: int) -> None:
        self.al_state, self.al_error, self.al_code = state, error, code
        struct.pack_into("<H", self.mem, REG_ALSTAT, int(state) | (AlState.ERROR if error else 0))
        struct.pack_into("<H", self.mem, REG_ALSTATCODE, code)

    def fail(self, state: AlState, code: int) -> None:
        """The subdevice drops to ``state`` on its own, with the error indication and a code."""
        self._set_al(state, True, code)

    def _al_control(self) -> None:
        (ctl,) = struct.unpack_from("<H", self.mem, REG_ALCTL)
        req, ack = ctl & 0x0F, bool(ctl & AlState.ACK)
        if self.al_error and not ack:
            return  # an error indication stays until acknowledged
        try:
            target = AlState(req)
        except ValueError:
            self._set_al(self.al_state, True, AL_UNKNOWN_STATE)
            return
        cur = self.al_state
        if target == cur:
            self._set_al(cur, False, 0)
            return
        if target == AlState.INIT:
            self._enter_init()
            return
        if (cur, target) not in _TRANSITIONS:
            self._set_al(cur, True, AL_INVALID_STATE_CHANGE)
            return
        if target == AlState.PRE_OP and cur == AlState.INIT and not self._mailbox_ok():
            self._set_al(cur, True, AL_INVALID_MAILBOX_CONFIG)
            return
        if target == AlState.SAFE_OP and cur == AlState.PRE_OP:
            code = self._build_maps()
            if code:
                self._set_al(cur, True, code)
                return
        self._set_al(target, False, 0)

    def _enter_init(self) -> None:
        self._sm_full = [False] * 8
        self._mbx_queue.clear()
        self._seg_upload = self._seg_download = None
        self._mbx_in_pending = False
        self._refresh_sm_status()
        self._set_al(AlState.INIT, False, 0)

    def _sm(self, n: int) -> tuple[int, int, int, int]:
        """(start, length, control, activate) of SM n."""
        start, length, ctl, _status, act, _pdi = struct.unpack_from(
            "<HHBBBB", self.mem, REG_SM0 + 8 * n
        )
        return start, length, ctl, act

    def _mailbox_ok(self) -> bool:
        s0, l0, _, a0 = self._sm(0)
        s1, l1, _, a1 = self._sm(1)
        return (s0, l0, s1, l1) == (MBX_START, MBX_SIZE, MBX_START + MBX_SIZE, MBX_SIZE) and bool(
            a0 & a1 & 1
        )

    def _pdo_layout(self, assign: int) -> list[Entry] | int:
        od = self.od
        entries: list[Entry] = []
        for k in range(1, int(od.get(assign, 0)) + 1):
            pdo = int(od.get(assign, k))
            for m in range(1, int(od.get(pdo, 0)) + 1):
                word = int(od.get(pdo, m))
                e = od.entry(word >> 16, (word >> 8) & 0xFF)
                if isinstance(e, int) or e.bits != word & 0xFF:
                    return -1
                entries.append(e)
        return entries

    def _build_maps(self) -> int:
        """Freeze the PDO mapping into the process-data SMs; an AL status code if the SMs the
        master configured do not match it."""
        maps = []
        for assign, sm, code in (
            (0x1C12, 2, AL_INVALID_OUTPUT_CONFIG),
            (0x1C13, 3, AL_INVALID_INPUT_CONFIG),
        ):
            entries = self._pdo_layout(assign) if assign in self.od.objects else []
            if isinstance(entries, int):
                return code
            size = sum(e.bits for e in entries) // 8
            start, length, _ctl, act = self._sm(sm)
            if size and (length != size or not act & 1):
                return code
            mapped, off = [], 0
            for e in entries:
                mapped.append(_Mapped(e, start + off))
                off += e.bits // 8
            maps.append(mapped)
        self._out_map, self._in_map = maps
        return 0

    # ------------------------------------------------------------------ process data

    def outputs_to_od(self) -> None:
        """The outputs the last frames wrote (SM2 buffer) into their objects."""
        mem = self.mem
        for m in self._out_map:
            (m.entry.value,) = m.st.unpack_from(mem, m.offset)

    def od_to_inputs(self) -> None:
        """The mapped input objects into the SM3 buffer (what the next LRD/LRW reads)."""
        mem = self.mem
        for m in self._in_map:
            m.st.pack_into(mem, m.offset, m.entry.value)

    def logical(self, cmd: int, laddr: int, buf: bytearray, data: int, n: int) -> int:
        """One logical datagram through this subdevice's FMMUs; its WKC increment."""
        if self.drop_logical:
            return 0
        state = self.al_state
        mem = self.mem
        read = write = False
        end = laddr + n
        for k in range(8):
            base = REG_FMMU0 + 16 * k
            if not mem[base + 12] & 1:
                continue
            lstart, llen, _sb, _eb, pstart, _pb, ftype = struct.unpack_from("<IHBBHBB", mem, base)
            lo, hi = max(laddr, lstart), min(end, lstart + llen)
            if lo >= hi:
                continue
            p = pstart + (lo - lstart)
            d = data + (lo - laddr)
            if ftype & 1 and cmd != Cmd.LWR and state in (AlState.SAFE_OP, AlState.OP):
                buf[d : d + hi - lo] = mem[p : p + hi - lo]
                read = True
            if ftype & 2 and cmd != Cmd.LRD and state == AlState.OP:
                mem[p : p + hi - lo] = buf[d : d + hi - lo]
                write = True
                self.outputs_fresh = True
        if cmd == Cmd.LRW:
            return (1 if read else 0) + (2 if write else 0)
        return 1 if (read or write) else 0

    # ------------------------------------------------------------------ physical access

    def read(self, ado: int, buf: bytearray, data: int, n: int) -> bool:
        """A physical read into ``buf[data:data+n]``; False: blocked (not counted)."""
        end = ado + n
        if end > MEM_SIZE:
            return False
        s1, l1, _, a1 = self._sm(1)
        touches_mbx = a1 & 1 and ado < s1 + l1 and end > s1
        if touches_mbx and not self._sm_full[1]:
            return False  # an empty read mailbox is not readable
        buf[data : data + n] = self.mem[ado:end]
        if touches_mbx and end >= s1 + l1:
            self._sm_full[1] = False  # the last byte read: the mailbox is free again
            self._refresh_sm_status()
        return True

    def read_or(self, ado: int, buf: bytearray, data: int, n: int) -> bool:
        """A broadcast read: the register ORed into the datagram data."""
        end = ado + n
        if end > MEM_SIZE:
            return False
        mem = self.mem
        for i in range(n):
            buf[data + i] |= mem[ado + i]
        return True

    def write(self, ado: int, src: bytes | bytearray | memoryview) -> bool:
        """A physical write; False: blocked (not counted)."""
        n = len(src)
        end = ado + n
        if end > MEM_SIZE:
            return False
        mem = self.mem
        s0, l0, _, a0 = self._sm(0)
        touches_mbx = a0 & 1 and ado < s0 + l0 and end > s0
        if touches_mbx and self._sm_full[0]:
            return False  # a full write mailbox takes nothing
        old_act1 = mem[REG_SM0 + 8 + 6]
        if ado <= REG_EEPCTL + 1 and end > REG_EEPCTL:
            # the EEPROM status bits are read-only: keep them over the written command
            mem[ado:end] = src
            self._eeprom_command()
        else:
            mem[ado:end] = src
        if ado < REG_SM0 + 8 * 8 and end > REG_SM0:
            self._refresh_sm_status()
            if (mem[REG_SM0 + 8 + 6] ^ old_act1) & 0x02:
                self._mbx_repeat()
        if ado <= REG_ALCTL + 1 and end > REG_ALCTL:
            self._al_control()
        if touches_mbx and end >= s0 + l0:
            self._sm_full[0] = True
            self._mbx_in_pending = True
            self._refresh_sm_status()
        return True

    def _eeprom_command(self) -> None:
        mem = self.mem
        (ctl,) = struct.unpack_from("<H", mem, REG_EEPCTL)
        if ctl & EEP_CMD_MASK == EEP_CMD_READ:
            (addr,) = struct.unpack_from("<I", mem, REG_EEPADR)
            chunk = self.sii[2 * addr : 2 * addr + 8]
            mem[REG_EEPDAT : REG_EEPDAT + 8] = chunk + b"\xff" * (8 - len(chunk))
        struct.pack_into("<H", mem, REG_EEPCTL, EEP_STATUS)

    def _refresh_sm_status(self) -> None:
        mem = self.mem
        for k in range(8):
            base = REG_SM0 + 8 * k
            mem[base + 5] = 0x08 if self._sm_full[k] else 0x00

    def _mbx_repeat(self) -> None:
        """A repeat request (0x080E bit 1 toggled): offer the last response again, then ack."""
        mem = self.mem
        if not self._sm_full[1] and self._mbx_last:
            self._place(self._mbx_last)
        mem[REG_SM0 + 8 + 7] = (mem[REG_SM0 + 8 + 7] & ~0x02) | (mem[REG_SM0 + 8 + 6] & 0x02)

    # ------------------------------------------------------------------ mailbox

    def end_of_frame(self) -> None:
        """What the subdevice's firmware does between frames: serve the write mailbox, move the
        next queued message into the read mailbox."""
        if self._mbx_in_pending:
            self._mbx_in_pending = False
            s0, l0, _, _ = self._sm(0)
            request = bytes(self.mem[s0 : s0 + l0])
            self._sm_full[0] = False
            self._refresh_sm_status()
            self._mailbox(request)
        if not self._sm_full[1] and self._mbx_queue:
            self._place(self._mbx_queue.popleft())

    def _place(self, msg: bytes) -> None:
        s1, l1, _, _ = self._sm(1)
        self.mem[s1 : s1 + l1] = msg[:l1].ljust(l1, b"\x00")
        self._mbx_last = msg
        self._sm_full[1] = True
        self._refresh_sm_status()

    def _send_mbx(self, mtype: int, body: bytes) -> None:
        self._mbx_cnt = self._mbx_cnt % 7 + 1
        msg = struct.pack("<HHBB", len(body), 0, 0, mtype | (self._mbx_cnt << 4)) + body
        self._mbx_queue.append(msg)

    def emergency(self, error_code: int, error_register: int, data: bytes = b"") -> None:
        """Queue a CoE emergency (CiA 301 EMCY over the mailbox)."""
        self._send_mbx(
            MBX_TYPE_COE,
            struct.pack("<HHB", COE_EMERGENCY << 12, error_code, error_register)
            + data[:5].ljust(5, b"\x00"),
        )
        self.emcy_sent += 1

    def _mailbox(self, req: bytes) -> None:
        length, _addr, _prio, mtype = struct.unpack_from("<HHBB", req, 0)
        if mtype & 0x0F != MBX_TYPE_COE:
            # mailbox error: unsupported protocol (ETG.1000.4 Table 29, 0x0002)
            self._send_mbx(MBX_TYPE_ERR, struct.pack("<HH", 0x0001, 0x0002))
            return
        body = req[6 : 6 + length]
        (coe,) = struct.unpack_from("<H", body, 0)
        if coe >> 12 != COE_SDO_REQ or len(body) < 10:
            self._send_mbx(MBX_TYPE_ERR, struct.pack("<HH", 0x0001, 0x0006))
            return
        self._sdo(body)

    def _sdo_reply(self, cmd: int, index: int, sub: int, payload: bytes) -> None:
        self._send_mbx(
            MBX_TYPE_COE, struct.pack("<HBHB", COE_SDO_RES << 12, cmd, index, sub) + payload
        )

    def _abort(self, index: int, sub: int, code: int) -> None:
        self._seg_upload = self._seg_download = None
        self._send_mbx(
            MBX_TYPE_COE,
            struct.pack("<HBHBI", COE_SDO_REQ << 12, 0x80, index, sub, code),
        )

    def _sdo(self, body: bytes) -> None:
        cmd = body[2]
        index, sub = struct.unpack_from("<HB", body, 3)
        ccs = cmd >> 5
        ca = bool(cmd & 0x10) and ccs in (1, 2)
        room = MBX_SIZE - 6 - 10  # data bytes in one normal upload response
        if ccs == 2:  # upload init
            self._seg_upload = None
            if ca:
                data = self.od.complete(index, sub)
            else:
                e = self.od.entry(index, sub)
                data = e if isinstance(e, int) else e.pack()
            if isinstance(data, int):
                self._abort(index, sub, data)
                return
            if len(data) <= 4 and not ca:
                self._sdo_reply(0x43 | ((4 - len(data)) << 2), index, sub, data.ljust(4, b"\x00"))
                return
            first, rest = data[:room], data[room:]
            self._sdo_reply(0x41, index, sub, struct.pack("<I", len(data)) + first)
            if rest:
                self._seg_upload = (index, sub, rest, 0)
            return
        if ccs == 3:  # upload segment
            seg = self._seg_upload
            toggle = cmd & 0x10
            if seg is None:
                self._abort(index, sub, ABORT_COMMAND)
                return
            s_index, s_sub, rest, want = seg
            if toggle != want:
                self._abort(s_index, s_sub, ABORT_TOGGLE)
                return
            chunk, rest = rest[: MBX_SIZE - 6 - 3], rest[MBX_SIZE - 6 - 3 :]
            last = not rest
            scmd = toggle | (0x01 if last else 0)
            if len(chunk) < 7:
                scmd |= (7 - len(chunk)) << 1
                chunk = chunk.ljust(7, b"\x00")
            self._send_mbx(MBX_TYPE_COE, struct.pack("<HB", COE_SDO_RES << 12, scmd) + chunk)
            self._seg_upload = None if last else (s_index, s_sub, rest, want ^ 0x10)
            return
        if ccs == 1:  # download init
            self._seg_download = None
            if cmd & 0x02:  # expedited
                n = 4 - ((cmd >> 2) & 0x03) if cmd & 0x01 else 4
                code = self._store(index, sub, ca, body[6 : 6 + n])
            else:
                (size,) = struct.unpack_from("<I", body, 6)
                got = bytearray(body[10 : 10 + min(size, len(body) - 10)])
                if len(got) < size:
                    self._seg_download = (index, sub, ca, got, size)
                    self._sdo_reply(0x60, index, sub, b"\x00" * 4)
                    return
                code = self._store(index, sub, ca, bytes(got))
            if code:
                self._abort(index, sub, code)
            else:
                self._sdo_reply(0x60, index, sub, b"\x00" * 4)
            return
        if ccs == 0:  # download segment
            dl = self._seg_download
            if dl is None:
                self._abort(index, sub, ABORT_COMMAND)
                return
            d_index, d_sub, d_ca, got, size = dl
            seg_len = len(body) - 3
            if cmd & 0x01 and seg_len == 7:
                seg_len = 7 - ((cmd >> 1) & 0x07)
            got += body[3 : 3 + seg_len]
            toggle = cmd & 0x10
            if cmd & 0x01:
                self._seg_download = None
                code = self._store(d_index, d_sub, d_ca, bytes(got[:size]))
                if code:
                    self._abort(d_index, d_sub, code)
                    return
            self._send_mbx(
                MBX_TYPE_COE, struct.pack("<HB", COE_SDO_RES << 12, 0x20 | toggle) + b"\x00" * 7
            )
            return
        if ccs == 4:  # abort from the master
            self._seg_upload = self._seg_download = None
            return
        self._abort(index, sub, ABORT_COMMAND)

    def _store(self, index: int, sub: int, ca: bool, data: bytes) -> int:
        if index in (0x1C12, 0x1C13) or 0x1600 <= index <= 0x1BFF:
            if self.al_state != AlState.PRE_OP:
                return ABORT_STATE  # the PDO mapping changes only in PRE-OP
        if ca:
            return self.od.write_complete(index, sub, data)
        e = self.od.entry(index, sub)
        if isinstance(e, int):
            return e
        if not e.writable:
            return ABORT_READ_ONLY
        if e.fmt == "s":
            e.value = data
            return 0
        size = struct.calcsize("<" + e.fmt)
        if len(data) < size:
            return ABORT_LENGTH
        (e.value,) = struct.unpack_from("<" + e.fmt, data, 0)
        return 0
