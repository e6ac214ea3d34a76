"""Types of the compiled kernel rtdaemon/audit/_pack_kernel.c (see its header comment)."""

from collections.abc import Sequence
from typing import Any

import can

U8: int
U16: int
U32: int
F32: int
F64: int

class FramePacker:
    def __init__(
        self,
        ring: Any,
        capacity: int,
        itemsize: int,
        width: int,
        channels: dict[Any, int],
        flags: Sequence[int],
        check_mask: int,
    ) -> None: ...
    def pack(self, msgs: list[can.Message], start: int, n: int) -> int: ...
    def pack_one(self, msg: can.Message, n: int) -> bool: ...

class RowPacker:
    def __init__(
        self,
        stage: Any,
        template: bytes,
        scalars: list[tuple[int, int]],
        arrays: list[tuple[int, int, int, Any]],
    ) -> None: ...
    def pack(self, *values: Any) -> None: ...
