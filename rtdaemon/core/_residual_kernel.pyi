"""Type stub of the compiled kernel (rtdaemon/core/_residual_kernel.c)."""

from typing import Any

class ResidualKernel:
    """The residual pipeline's arithmetic over its own arrays (built by ResidualPipeline)."""

    def __init__(
        self,
        n: int,
        keep: object,
        dynamics: tuple[Any, Any, Any, Any, Any, Any],
        friction: tuple[Any, Any, Any, Any] | None,
        observers: tuple[tuple[Any, Any, Any, int], ...],
        thresholds: tuple[Any, ...],
        detector: tuple[Any, Any, Any, Any, Any],
        last: tuple[Any, Any],
    ) -> None: ...
    def step(
        self, q: Any, qd: Any, tau: Any, started: bool, alpha: float, inv_dt: float, /
    ) -> int: ...
