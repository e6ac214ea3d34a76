"""AUTOSAR E2E Profile 1: data-id CRC and the receiver's alive-counter check.

Sender side: the counter runs 0..14 and wraps to 0 (Profile 1 never sends 15); the CRC is
CRC-8-SAE-J1850 over the data id (here the 11-bit CAN identifier, low byte then high byte:
``E2E_P01_DATAID_BOTH``) followed by the payload without its CRC byte. Where Profile 1 puts
CRC and counter at configurable offsets, this frame set puts them in a fixed trailer (counter in
the low nibble of byte N-2, CRC in byte N-1) so every message has the same layout.

Receiver side: :class:`E2EP01Receiver` is the ``E2E_P01Check`` state machine, one per data id,
reduced to its counter logic (the codec has already checked the CRC and reports a bad one as
:attr:`FrameStatus.BAD_CRC`; feed that in with :meth:`E2EP01Receiver.wrong_crc`). No bus, no
clock: one call per receive cycle.
"""

from dataclasses import dataclass, field
from enum import IntEnum

from drivers.crc8 import crc8_sae_j1850, update

__all__ = [
    "E2E_P01_COUNTER_MODULO",
    "E2E_P01_MAX_COUNTER",
    "E2EP01Receiver",
    "E2EP01Status",
    "crc_seed_register",
    "data_id_bytes",
    "delta_counter",
    "e2e_p01_crc",
    "next_counter",
]

#: Largest alive counter value a Profile 1 sender emits; 15 is invalid.
E2E_P01_MAX_COUNTER = 14
#: Counters wrap modulo 15 (0..14).
E2E_P01_COUNTER_MODULO = 15


class E2EP01Status(IntEnum):
    """``E2E_P01CheckStatusType`` (AUTOSAR E2E library); member X is ``E2E_P01STATUS_X``."""

    OK = 0x00
    NONEWDATA = 0x01
    WRONGCRC = 0x02
    SYNC = 0x03
    INITIAL = 0x04
    REPEATED = 0x08
    OKSOMELOST = 0x20
    WRONGSEQUENCE = 0x40


def data_id_bytes(can_id: int) -> bytes:
    """The two data-id bytes that open the CRC (``E2E_P01_DATAID_BOTH``: low, then high)."""
    return bytes((can_id & 0xFF, (can_id >> 8) & 0xFF))


def crc_seed_register(can_id: int) -> int:
    """CRC register after the data id: constant per frame, precomputed by the codec."""
    return update(0xFF, data_id_bytes(can_id))


def e2e_p01_crc(can_id: int, payload_without_crc: bytes) -> int:
    """The CRC byte a sender puts in the trailer of frame ``can_id``."""
    return crc8_sae_j1850(payload_without_crc, start_register=crc_seed_register(can_id))


def next_counter(counter: int) -> int:
    """The sender's next alive counter: 0..14, then 0 again."""
    return (counter + 1) % E2E_P01_COUNTER_MODULO


def delta_counter(last_counter: int, new_counter: int) -> int:
    """Forward distance from ``last_counter`` to ``new_counter`` on the 0..14 ring."""
    return (new_counter - last_counter) % E2E_P01_COUNTER_MODULO


@dataclass(slots=True)
class E2EP01Receiver:
    """Receiver state of one data id (``E2E_P01ReceiverStateType`` plus its config).

    :param max_delta_counter_init: ``MaxDeltaCounterInit``: largest counter jump accepted as
        OKSOMELOST right after a valid frame; the limit grows by one for every cycle without
        new data (so lost frames that also left no-new-data cycles are still recognised).
    :param max_no_new_or_repeated_data: ``MaxNoNewOrRepeatedData``: after more cycles than this
        without a fresh counter, the next frames report SYNC for ``sync_counter_init`` frames.
    :param sync_counter_init: ``SyncCounterInit``; 0 disables the SYNC state.
    """

    max_delta_counter_init: int = 1
    max_no_new_or_repeated_data: int = E2E_P01_MAX_COUNTER
    sync_counter_init: int = 0
    last_valid_counter: int = field(default=0, init=False)
    max_delta_counter: int = field(default=0, init=False)
    wait_for_first_data: bool = field(default=True, init=False)
    lost_data: int = field(default=0, init=False)
    no_new_or_repeated_data_counter: int = field(default=0, init=False)
    sync_counter: int = field(default=0, init=False)
    status: E2EP01Status = field(default=E2EP01Status.NONEWDATA, init=False)

    def __post_init__(self) -> None:
        if not 1 <= self.max_delta_counter_init <= E2E_P01_MAX_COUNTER:
            raise ValueError(f"max_delta_counter_init {self.max_delta_counter_init} not in 1..14")
        self.max_delta_counter = self.max_delta_counter_init

    def _begin_cycle(self) -> None:
        if self.max_delta_counter < E2E_P01_MAX_COUNTER:
            self.max_delta_counter += 1

    def _count_no_new(self) -> None:
        if self.no_new_or_repeated_data_counter < E2E_P01_MAX_COUNTER:
            self.no_new_or_repeated_data_counter += 1

    def no_new_data(self) -> E2EP01Status:
        """This receive cycle brought no frame of this data id."""
        self._begin_cycle()
        self._count_no_new()
        self.status = E2EP01Status.NONEWDATA
        return self.status

    def wrong_crc(self) -> E2EP01Status:
        """This cycle's frame failed the CRC (the codec said BAD_CRC)."""
        self._begin_cycle()
        self.status = E2EP01Status.WRONGCRC
        return self.status

    def check(self, counter: int) -> E2EP01Status:
        """This cycle's frame passed the CRC and carries alive counter ``counter`` (0..14).

        The state machine of ``_begin_cycle``, ``_count_no_new`` and the acceptance of a new
        counter, written in line: the daemon calls this for every source frame, and three
        Python calls fewer per frame are ~0.3 µs (``tests/drivers/test_drivers_e2e.py`` runs it
        against the helpers' composition as it was, state field by state field)."""
        if not 0 <= counter <= E2E_P01_MAX_COUNTER:
            raise ValueError(f"alive counter {counter} not in 0..14 (Profile 1)")
        if self.max_delta_counter < E2E_P01_MAX_COUNTER:  # _begin_cycle
            self.max_delta_counter += 1
        if self.wait_for_first_data:
            self.wait_for_first_data = False
            self.max_delta_counter = self.max_delta_counter_init
            self.last_valid_counter = counter
            self.status = E2EP01Status.INITIAL
            return E2EP01Status.INITIAL
        delta = (counter - self.last_valid_counter) % E2E_P01_COUNTER_MODULO
        if delta == 0:
            if self.no_new_or_repeated_data_counter < E2E_P01_MAX_COUNTER:  # _count_no_new
                self.no_new_or_repeated_data_counter += 1
            status = E2EP01Status.REPEATED
        elif delta <= self.max_delta_counter:  # delta 1 (OK) is within every limit
            # _accept
            self.max_delta_counter = self.max_delta_counter_init
            self.lost_data = delta - 1
            self.last_valid_counter = counter
            if self.no_new_or_repeated_data_counter > self.max_no_new_or_repeated_data:
                # too long without fresh data: re-synchronise before trusting the stream
                self.sync_counter = self.sync_counter_init
            self.no_new_or_repeated_data_counter = 0
            if self.sync_counter > 0:
                self.sync_counter -= 1
                status = E2EP01Status.SYNC
            else:
                status = E2EP01Status.OK if delta == 1 else E2EP01Status.OKSOMELOST
        else:
            # A jump too far. As in the standard, the reference counter moves only when a SYNC
            # phase follows (sync_counter_init > 0); otherwise the stream is let back in when
            # its counter comes round to the last valid one, within 15 frames.
            self.no_new_or_repeated_data_counter = 0
            self.sync_counter = self.sync_counter_init
            if self.sync_counter > 0:
                self.max_delta_counter = self.max_delta_counter_init
                self.last_valid_counter = counter
            status = E2EP01Status.WRONGSEQUENCE
        self.status = status
        return status
