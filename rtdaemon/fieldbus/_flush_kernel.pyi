"""Stub of the compiled kernel rtdaemon.fieldbus._flush_kernel (see _flush_kernel.c)."""

from collections.abc import Sequence
from typing import Any

NOT_CLEAN: int

class FlushKernel:
    """The batch collector's clean flush and common gather, built once on its objects."""

    def __init__(
        self,
        *,
        buf: bytearray,
        crc_table: bytes,
        e2e_state: Any,
        e2e_next: Any,
        e2e_code: Any,
        motor_position_rad: Any,
        motor_velocity_rad_s: Any,
        previous_position: Any,
        torque_nm: Any,
        drive_status: Any,
        daq_status: Any,
        pending: list[bool],
        t_pending: list[float],
        t_rx: list[float],
        got: list[bool],
        order: list[int],
        row_of_id: dict[int, int],
        rows: tuple[tuple[int, int, int], ...],
        fields: Sequence[tuple[int, int, int, int, float, float, int, int, int]],
        bound_sq: Sequence[float],
        inv_period: float,
        n_joints: int,
        slow_gather: Any,
    ) -> None: ...
    def flush(self) -> int:
        """2 * rows booked + (a status nibble not OK), or -1: not the clean case, nothing
        changed."""
    def gather(self, can_id: int, data: Any, t_rx_s: float) -> bool:
        """The common frame copied into its row (False); any other through ``slow_gather``."""
    def gather_many(self, msgs: list[Any], start: int, t_rx_s: float) -> int:
        """:meth:`gather` of ``msgs[start:]`` up to the first error or own frame: 2 * the
        index it stopped at + (any brought fresh values)."""
    def crc_ok(self, row: int) -> bool:
        """Row ``row``'s E2E CRC holds (tests)."""
    def values(self) -> list[float | None]:
        """Every row's decoded values in value-vector order (tests)."""
