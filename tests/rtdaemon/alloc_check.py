"""How much a hot-path call allocates, net, over many calls (the audit tests' method)."""

import gc
import tracemalloc
from collections.abc import Callable


def net_bytes(call: Callable[[], object], calls: int = 20_000) -> int:
    """Bytes still allocated after ``calls`` calls, warmed up first. A per-call allocation
    that is kept shows as ``calls`` x tens of bytes; a leak-free one as a few hundred."""
    for _ in range(200):
        call()
    gc.collect()
    tracemalloc.start()
    try:
        for _ in range(100):
            call()
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(calls):
            call()
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    return after - before
