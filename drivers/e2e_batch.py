"""AUTOSAR E2E Profile 1 receivers of many data ids advanced in one call: a transition table.

:class:`E2EP01Batch` holds the receiver state of ``n`` data ids (the sources of one frame
set) as one integer per id and advances all of them at once by two table lookups (``numpy``
``take``), one input per id: an alive counter 0..14 (``check``), :data:`IN_WRONG_CRC`,
:data:`IN_NO_NEW_DATA`, or :data:`IN_NONE` (nothing happened to this id).

The table is not a second implementation of the standard: it is *generated* from
:class:`drivers.e2e.E2EP01Receiver` (the reference) by walking every state reachable from a new
receiver under every input, so the batch receivers are the reference's state machine by
construction (``tests/drivers/test_drivers_e2e_batch.py`` replays random input streams through
both). Of a receiver's fields the state keeps those that decide a later result
(``wait_for_first_data``, ``last_valid_counter``, ``max_delta_counter``,
``no_new_or_repeated_data_counter``); ``status`` is what :meth:`E2EP01Batch.step` returns, and
``lost_data`` (read by no decision) is not kept. Only the configuration every source receiver
of the collector uses (the defaults: ``max_delta_counter_init`` 1, no SYNC phase) is tabled.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from drivers.e2e import E2E_P01_MAX_COUNTER, E2EP01Receiver, E2EP01Status

__all__ = [
    "CODE_FRESH",
    "CODE_NONE",
    "CODE_REPEATED",
    "CODE_WRONG_CRC",
    "CODE_WRONG_SEQUENCE",
    "E2EP01Batch",
    "IN_BAD_COUNTER",
    "IN_NONE",
    "IN_NO_NEW_DATA",
    "IN_WRONG_CRC",
    "N_INPUTS",
]

#: inputs besides the counters 0..14: a frame whose counter is 15 (no receiver call: the
#: codec refuses it), a CRC failure, a cycle without a frame, nothing
IN_BAD_COUNTER = 15
IN_WRONG_CRC = 16
IN_NO_NEW_DATA = 17
IN_NONE = 18
N_INPUTS = 19

#: result codes of one step: the values are used (OK, OKSOMELOST, INITIAL), no check was
#: made (IN_BAD_COUNTER, IN_NO_NEW_DATA, IN_NONE), a repeated counter, a counter jump (or a
#: SYNC phase, never entered with these defaults), a CRC failure
CODE_FRESH = 0
CODE_NONE = 1
CODE_REPEATED = 2
CODE_WRONG_SEQUENCE = 3
CODE_WRONG_CRC = 4

_FRESH = (E2EP01Status.OK, E2EP01Status.OKSOMELOST, E2EP01Status.INITIAL)
_STATE_FIELDS = (
    "wait_for_first_data",
    "last_valid_counter",
    "max_delta_counter",
    "no_new_or_repeated_data_counter",
)


def _apply(state: tuple, inp: int) -> tuple[tuple, int]:
    r = E2EP01Receiver()
    for name, value in zip(_STATE_FIELDS, state, strict=True):
        setattr(r, name, value)
    if inp <= E2E_P01_MAX_COUNTER:
        status = r.check(inp)
        code = (
            CODE_FRESH
            if status in _FRESH
            else CODE_REPEATED
            if status is E2EP01Status.REPEATED
            else CODE_WRONG_SEQUENCE
        )
    elif inp == IN_WRONG_CRC:
        r.wrong_crc()
        code = CODE_WRONG_CRC
    elif inp == IN_NO_NEW_DATA:
        r.no_new_data()
        code = CODE_NONE
    else:  # IN_BAD_COUNTER, IN_NONE: the receiver is not called
        code = CODE_NONE
    if r.sync_counter:  # the defaults have no SYNC phase; a table of them cannot hold one
        raise AssertionError("E2E table: a SYNC phase under the default receiver config")
    return tuple(getattr(r, name) for name in _STATE_FIELDS), code


@lru_cache(maxsize=1)
def _table() -> tuple[np.ndarray, np.ndarray, tuple[tuple, ...]]:
    """(next state index * N_INPUTS, result code, states): flat, indexed by
    ``state * N_INPUTS + input``; state 0 is a new receiver. Built once per process (3 256
    reachable states, a fraction of a second)."""
    first = tuple(getattr(E2EP01Receiver(), name) for name in _STATE_FIELDS)
    index = {first: 0}
    states = [first]
    nxt: list[int] = []
    codes: list[int] = []
    i = 0
    while i < len(states):
        state = states[i]
        for inp in range(N_INPUTS):
            after, code = _apply(state, inp)
            j = index.get(after)
            if j is None:
                j = index[after] = len(states)
                states.append(after)
            nxt.append(j * N_INPUTS)
            codes.append(code)
        i += 1
    return np.array(nxt, dtype=np.intp), np.array(codes, dtype=np.int8), tuple(states)


class E2EP01Batch:
    """``n`` E2E Profile 1 receivers (default config), advanced together by :meth:`step`."""

    def __init__(self, n: int) -> None:
        self._next, self._code, self._states = _table()
        #: per id: state index * N_INPUTS (so one add makes the table index)
        self.state = np.zeros(n, dtype=np.intp)
        self._index = np.zeros(n, dtype=np.intp)
        self._codes = np.zeros(n, dtype=np.int8)
        self._fresh_of = self._code == CODE_FRESH
        #: per id: the last step's result was CODE_FRESH (a reused array)
        self.fresh = np.zeros(n, dtype=bool)

    def step(self, inputs: np.ndarray) -> np.ndarray:
        """One input per id (see the module docstring); the result codes (a reused array;
        :attr:`fresh` says which are CODE_FRESH)."""
        index = self._index
        np.add(self.state, inputs, out=index)
        # mode "clip": the indices are the table's by construction, and numpy's default
        # ("raise") buffers the output
        self._code.take(index, out=self._codes, mode="clip")
        self._fresh_of.take(index, out=self.fresh, mode="clip")
        self._next.take(index, out=self.state, mode="clip")
        return self._codes

    def tables(self) -> tuple[np.ndarray, np.ndarray]:
        """(next state index * N_INPUTS, result code), indexed by ``state + input``: the
        transition table a compiled step reads (shared, never written)."""
        return self._next, self._code

    def last_valid_counter(self, i: int) -> int:
        """Id ``i``'s reference counter (the duplicate test of a collector needs it)."""
        return int(self._states[int(self.state[i]) // N_INPUTS][1])

    def receiver(self, i: int) -> E2EP01Receiver:
        """Id ``i``'s state as a reference receiver (tests, a debugger)."""
        r = E2EP01Receiver()
        for name, value in zip(
            _STATE_FIELDS, self._states[int(self.state[i]) // N_INPUTS], strict=True
        ):
            setattr(r, name, value)
        return r
