"""AUTOSAR E2E Profile 1 receiver counter check."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.e2e import (
    E2E_P01_MAX_COUNTER,
    E2EP01Receiver,
    E2EP01Status,
    delta_counter,
    next_counter,
)

S = E2EP01Status


def test_status_values_are_the_autosar_ones():
    assert {s.name: s.value for s in S} == {
        "OK": 0x00,
        "NONEWDATA": 0x01,
        "WRONGCRC": 0x02,
        "SYNC": 0x03,
        "INITIAL": 0x04,
        "REPEATED": 0x08,
        "OKSOMELOST": 0x20,
        "WRONGSEQUENCE": 0x40,
    }


def test_counter_wraps_after_14():
    assert next_counter(13) == 14
    assert next_counter(14) == 0
    assert E2E_P01_MAX_COUNTER == 14
    assert delta_counter(14, 0) == 1
    assert delta_counter(3, 3) == 0
    assert delta_counter(5, 4) == 14


def test_sequence_ok_repeated_lost_wrong():
    rx = E2EP01Receiver(max_delta_counter_init=2)
    assert rx.check(7) is S.INITIAL
    assert rx.check(8) is S.OK
    assert rx.check(8) is S.REPEATED
    assert rx.check(9) is S.OK
    assert rx.check(11) is S.OKSOMELOST and rx.lost_data == 1
    # the accepted gap is max_delta_counter_init + 1: the limit grows by one each cycle
    assert rx.check(14) is S.OKSOMELOST and rx.lost_data == 2
    assert rx.check(5) is S.WRONGSEQUENCE


def test_wrap_around_is_ok():
    rx = E2EP01Receiver()
    rx.check(14)
    assert rx.check(0) is S.OK
    assert rx.lost_data == 0


def test_no_new_data_widens_the_accepted_gap():
    rx = E2EP01Receiver(max_delta_counter_init=1)
    rx.check(0)
    assert rx.no_new_data() is S.NONEWDATA
    assert rx.no_new_data() is S.NONEWDATA
    # two silent cycles: a jump of 3 is tolerated as frames lost
    assert rx.check(3) is S.OKSOMELOST
    assert rx.lost_data == 2
    assert rx.check(6) is S.WRONGSEQUENCE


def test_wrong_sequence_recovers_when_the_counter_comes_round():
    rx = E2EP01Receiver(max_delta_counter_init=1)
    rx.check(0)
    stream = [c % 15 for c in range(7, 7 + 15)]
    statuses = [rx.check(c) for c in stream]
    assert statuses[0] is S.WRONGSEQUENCE
    assert statuses[-1] is S.OK
    assert len([s for s in statuses if s is S.WRONGSEQUENCE]) <= 14


def test_wrong_sequence_resyncs_at_once_with_a_sync_phase():
    rx = E2EP01Receiver(sync_counter_init=1)
    rx.check(0)
    assert rx.check(7) is S.WRONGSEQUENCE
    assert rx.check(8) is S.SYNC
    assert rx.check(9) is S.OK


def test_wrong_crc_is_recorded():
    rx = E2EP01Receiver()
    assert rx.wrong_crc() is S.WRONGCRC
    assert rx.status is S.WRONGCRC
    assert rx.check(0) is S.INITIAL


def test_sync_phase_after_long_silence():
    rx = E2EP01Receiver(max_no_new_or_repeated_data=2, sync_counter_init=2)
    rx.check(0)
    for _ in range(3):
        rx.no_new_data()
    assert rx.check(1) is S.SYNC
    assert rx.check(2) is S.SYNC
    assert rx.check(3) is S.OK


def test_counter_15_is_a_caller_error():
    with pytest.raises(ValueError):
        E2EP01Receiver().check(15)
    with pytest.raises(ValueError):
        E2EP01Receiver(max_delta_counter_init=0)


@given(st.integers(0, 14), st.integers(1, 200))
def test_sender_stream_is_always_ok(start, n):
    rx = E2EP01Receiver()
    counter = start
    assert rx.check(counter) is S.INITIAL
    for _ in range(n):
        counter = next_counter(counter)
        assert rx.check(counter) is S.OK


def _reference_accept(r: E2EP01Receiver, counter: int, ok_status: E2EP01Status) -> E2EP01Status:
    """The receiver's acceptance of a new counter as it was (its ``_accept`` helper)."""
    r.max_delta_counter = r.max_delta_counter_init
    r.lost_data = delta_counter(r.last_valid_counter, counter) - 1
    r.last_valid_counter = counter
    if r.no_new_or_repeated_data_counter > r.max_no_new_or_repeated_data:
        r.sync_counter = r.sync_counter_init
    r.no_new_or_repeated_data_counter = 0
    if r.sync_counter > 0:
        r.sync_counter -= 1
        return E2EP01Status.SYNC
    return ok_status


def _reference_check(r: E2EP01Receiver, counter: int) -> E2EP01Status:
    """E2EP01Receiver.check as it was, composed of the receiver's helpers (_begin_cycle,
    _count_no_new) and its acceptance (_reference_accept): the state machine the in-line check
    must be."""
    if not 0 <= counter <= E2E_P01_MAX_COUNTER:
        raise ValueError(f"alive counter {counter} not in 0..14 (Profile 1)")
    r._begin_cycle()
    if r.wait_for_first_data:
        r.wait_for_first_data = False
        r.max_delta_counter = r.max_delta_counter_init
        r.last_valid_counter = counter
        r.status = E2EP01Status.INITIAL
        return r.status
    delta = delta_counter(r.last_valid_counter, counter)
    if delta == 0:
        r._count_no_new()
        status = E2EP01Status.REPEATED
    elif delta == 1:
        status = _reference_accept(r, counter, E2EP01Status.OK)
    elif delta <= r.max_delta_counter:
        status = _reference_accept(r, counter, E2EP01Status.OKSOMELOST)
    else:
        r.no_new_or_repeated_data_counter = 0
        r.sync_counter = r.sync_counter_init
        if r.sync_counter > 0:
            r.max_delta_counter = r.max_delta_counter_init
            r.last_valid_counter = counter
        status = E2EP01Status.WRONGSEQUENCE
    r.status = status
    return status


_STATE = (
    "last_valid_counter",
    "max_delta_counter",
    "wait_for_first_data",
    "lost_data",
    "no_new_or_repeated_data_counter",
    "sync_counter",
    "status",
)


@pytest.mark.parametrize("seed", range(6))
def test_check_is_the_helpers_state_machine(seed):
    """The in-line check against the helpers' composition: random streams (mostly the next
    counter, repeats, small and large jumps, out-of-range counters, cycles with no data and
    bad CRCs) under random receiver settings; every result and state field equal, each step."""
    import random

    rng = random.Random(seed)
    kw = {
        "max_delta_counter_init": rng.randint(1, 14),
        "max_no_new_or_repeated_data": rng.randint(0, 14),
        "sync_counter_init": rng.choice([0, 0, 1, 3]),
    }
    fast, ref = E2EP01Receiver(**kw), E2EP01Receiver(**kw)
    counter = rng.randint(0, 14)
    for _ in range(20_000):
        u = rng.random()
        if u < 0.06:
            assert fast.no_new_data() == ref.no_new_data()
        elif u < 0.09:
            assert fast.wrong_crc() == ref.wrong_crc()
        else:
            step = rng.choice([1] * 12 + [0, 2, 3, 5, 9, 14])
            counter = (counter + step) % 15
            c = rng.choice([15, -1]) if rng.random() < 0.005 else counter
            try:
                want = _reference_check(ref, c)
            except ValueError:
                with pytest.raises(ValueError):
                    fast.check(c)
            else:
                assert fast.check(c) is want
        assert [getattr(fast, f) for f in _STATE] == [getattr(ref, f) for f in _STATE]
