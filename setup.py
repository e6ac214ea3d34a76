"""The compiled kernels of the hot path (everything else is in pyproject.toml).

Each kernel is one C file against CPython's own API and buffer protocol (no numpy headers, no
third-party build tool: gcc and Python.h are all a ``pip install`` from source needs). Each has a
pure-Python reference beside it that the daemon runs when the kernel is not importable, and a
property test proving both give the same results.

``-ffp-contract=off``: no fused multiply-add, so every product and sum is rounded as Python and
numpy round it; the kernels' floating-point results are then the reference's bit for bit where
the operations and their order are the same.

``optional``: where no C compiler is found the install goes on without the kernels (setuptools
says so) and the daemon runs the Python reference (``cycle.kernels: auto``; the start event
says which ran, ``compiled`` refuses to start). ``tests/loop/test_loop_kernels.py`` fails on an
install that lacks one: a broken kernel is not hidden by the fallback.
"""

from setuptools import Extension, setup

_FLAGS = ["-O2", "-std=c11", "-ffp-contract=off", "-Wall", "-Wextra", "-Wno-unused-parameter"]

#: (module, source): the kernels, each named by the job it does
KERNELS = [
    ("rtdaemon.core._residual_kernel", "rtdaemon/core/_residual_kernel.c"),
    ("rtdaemon.fieldbus._flush_kernel", "rtdaemon/fieldbus/_flush_kernel.c"),
    ("rtdaemon.audit._pack_kernel", "rtdaemon/audit/_pack_kernel.c"),
]

setup(
    ext_modules=[
        Extension(m, [src], extra_compile_args=_FLAGS, optional=True) for m, src in KERNELS
    ]
)
