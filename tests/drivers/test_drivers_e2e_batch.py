"""The tabled E2E receivers (drivers.e2e_batch) are the reference receivers, step for step."""

import random

import numpy as np
import pytest

from drivers.e2e import E2EP01Receiver, E2EP01Status
from drivers.e2e_batch import (
    CODE_FRESH,
    CODE_NONE,
    CODE_REPEATED,
    CODE_WRONG_CRC,
    CODE_WRONG_SEQUENCE,
    IN_BAD_COUNTER,
    IN_NO_NEW_DATA,
    IN_NONE,
    IN_WRONG_CRC,
    N_INPUTS,
    E2EP01Batch,
)

_FIELDS = (
    "wait_for_first_data",
    "last_valid_counter",
    "max_delta_counter",
    "no_new_or_repeated_data_counter",
)


def _reference_step(r: E2EP01Receiver, inp: int) -> int:
    if inp <= 14:
        s = r.check(inp)
        if s in (E2EP01Status.OK, E2EP01Status.OKSOMELOST, E2EP01Status.INITIAL):
            return CODE_FRESH
        return CODE_REPEATED if s is E2EP01Status.REPEATED else CODE_WRONG_SEQUENCE
    if inp == IN_WRONG_CRC:
        r.wrong_crc()
        return CODE_WRONG_CRC
    if inp == IN_NO_NEW_DATA:
        r.no_new_data()
    return CODE_NONE


@pytest.mark.parametrize("seed", range(8))
def test_random_streams_step_like_the_reference(seed):
    rng = random.Random(seed)
    n = 6
    refs = [E2EP01Receiver() for _ in range(n)]
    batch = E2EP01Batch(n)
    # streams that mostly count up, with losses, repeats, jumps, CRC failures and silence
    counters = [rng.randrange(15) for _ in range(n)]
    for step in range(3000):
        inputs = np.full(n, IN_NONE, dtype=np.intp)
        for i in range(n):
            r = rng.random()
            if r < 0.6:
                counters[i] = (counters[i] + 1) % 15
                inputs[i] = counters[i]
            elif r < 0.7:
                counters[i] = (counters[i] + rng.randrange(2, 15)) % 15
                inputs[i] = counters[i]
            elif r < 0.75:
                inputs[i] = counters[i]  # repeated
            elif r < 0.8:
                inputs[i] = IN_WRONG_CRC
            elif r < 0.9:
                inputs[i] = IN_NO_NEW_DATA
            elif r < 0.95:
                inputs[i] = IN_BAD_COUNTER
        want = [_reference_step(refs[i], int(inputs[i])) for i in range(n)]
        got = batch.step(inputs).tolist()
        assert got == want, (seed, step)
        for i in range(n):
            b = batch.receiver(i)
            for f in _FIELDS:
                assert getattr(b, f) == getattr(refs[i], f), (seed, step, i, f)
            assert batch.last_valid_counter(i) == refs[i].last_valid_counter


def test_every_code_occurs_and_the_table_is_small():
    """The walk reached the states that matter (each result), in a table of a few thousand."""
    batch = E2EP01Batch(1)
    seen = set()
    for inp in [3, 3, 4, 9, IN_WRONG_CRC, 10, IN_NO_NEW_DATA, 11, IN_BAD_COUNTER, IN_NONE]:
        seen.add(int(batch.step(np.array([inp], dtype=np.intp))[0]))
    assert seen == {CODE_FRESH, CODE_NONE, CODE_REPEATED, CODE_WRONG_CRC, CODE_WRONG_SEQUENCE}
    assert len(batch._states) < 10_000


def test_the_tables_a_compiled_step_reads_are_the_steps():
    """tables() (what rtdaemon.fieldbus._flush_kernel reads: next state and result code at
    state + input) gives, for every reachable state and input, what step() does."""
    nxt, code = E2EP01Batch(1).tables()
    assert nxt.dtype == np.intp and code.dtype == np.int8 and len(nxt) == len(code)
    n_states = len(code) // N_INPUTS
    batch = E2EP01Batch(n_states * N_INPUTS)
    batch.state[:] = np.repeat(np.arange(n_states, dtype=np.intp) * N_INPUTS, N_INPUTS)
    inputs = np.tile(np.arange(N_INPUTS, dtype=np.intp), n_states)
    index = batch.state + inputs
    codes = batch.step(inputs)
    assert np.array_equal(codes, code[index])
    assert np.array_equal(batch.state, nxt[index])
    assert np.array_equal(batch.fresh, code[index] == CODE_FRESH)
