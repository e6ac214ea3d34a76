"""Which implementation of a hot-path step runs: the compiled kernel or its Python reference.

The compiled kernels (``setup.py``: one C file each, built by ``pip install``) do a step's work
in one call; the Python code beside each is the reference they are tested equal to, and what
runs where a kernel is not built (a checkout used without installing, a platform without a
compiler). The choice is the config's ``cycle.kernels``:

* ``auto`` (the default): the kernel where it is importable, else the reference;
* ``compiled``: the kernel, and a clear error at start-up where it is not built;
* ``python``: the reference (to compare, or to rule the kernels out).

What ran is said at start-up and in every benchmark's output (:func:`describe`).
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import get_args

from rtdaemon.config import KernelChoice

__all__ = ["KERNEL_CHOICES", "KERNEL_MODULES", "KernelError", "load_kernel", "describe", "built"]

KERNEL_CHOICES: tuple[str, ...] = get_args(KernelChoice)

#: the kernels ``setup.py`` builds, by the step they do (each user names its module beside
#: its reference; ``tests/loop/test_loop_kernels.py`` holds the three lists equal)
KERNEL_MODULES: dict[str, str] = {
    "frame check": "rtdaemon.fieldbus._flush_kernel",
    "residual pipeline": "rtdaemon.core._residual_kernel",
    "audit packing": "rtdaemon.audit._pack_kernel",
}


class KernelError(RuntimeError):
    """``compiled`` was asked for and the kernel is not importable."""


def load_kernel(module: str, choice: str = "auto") -> ModuleType | None:
    """The kernel module ``module`` under ``choice``; None: run the Python reference."""
    if choice not in KERNEL_CHOICES:
        raise ValueError(f"kernels must be one of {KERNEL_CHOICES}, got {choice!r}")
    if choice == "python":
        return None
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        if choice == "compiled":
            raise KernelError(
                f"the compiled kernel {module} is not built ({exc}); install the package "
                "with pip (it compiles the kernels), or set cycle.kernels: python"
            ) from None
        return None


def describe(kernel: ModuleType | None) -> str:
    """``compiled`` or ``python``: what a step runs, for logs and benchmark headers."""
    return "python" if kernel is None else "compiled"


def built() -> dict[str, bool]:
    """Each kernel of :data:`KERNEL_MODULES`: importable here (``rtdaemon check-config``)."""
    out = {}
    for step, module in KERNEL_MODULES.items():
        try:
            importlib.import_module(module)
            out[step] = True
        except ImportError:
            out[step] = False
    return out
