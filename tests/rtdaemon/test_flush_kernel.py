"""rtdaemon.fieldbus._flush_kernel: its CRC and its decode are the codec's, row for row.

The kernel is reached through a BatchCollector (``kernels="compiled"``), which builds it on its
own buffer: each row is filled with a frame (hypothesis draws the payload bytes, with the right
CRC or not), and ``crc_ok(row)`` and ``values()`` are compared with ``FrameCodec.decode`` of
the same bytes, bit for bit (floats compared with ``==``: the same IEEE operations).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import FrameCodec, FrameStatus
from drivers.codec import default_codec
from drivers.e2e import e2e_p01_crc
from drivers.frameset import compile_dbc_bytes
from drivers.frameset_gen import generate_dbc
from rtdaemon.fieldbus.batch import BatchCollector
from rtdaemon.kernels import KernelError, load_kernel


class _Joint:
    torque_sensor_range_nm = 300.0
    gear_ratio = 100.0
    max_velocity_rad_s = 2.0
    position_min_rad = -2.9
    position_max_rad = 2.9


def _codec(joints: int) -> FrameCodec:
    if joints == 0:
        return default_codec()
    text = generate_dbc(f"arm{joints}", [_Joint()] * joints)
    return FrameCodec(compile_dbc_bytes(text.encode("ascii"), Path("<generated>")))


def _collector(joints: int, fd: bool) -> BatchCollector:
    codec = _codec(joints)
    return BatchCollector(codec, codec.n_joints, fd=fd, kernels="compiled")


def _expected_values(bat: BatchCollector, frames: list[bytes]) -> list[float]:
    """The codec's values in the kernel's value order: positions, velocities, then the
    torques in joint order (the torque frames carry the joints in order)."""
    n = bat.n
    decoded = [bat.codec.decode(i, f) for i, f in zip(bat.source_ids, frames, strict=True)]
    pos = [d.values[0] for d in decoded[:n]]
    vel = [d.values[1] for d in decoded[:n]]
    torques = [v for d in decoded[n:] for v in d.values]
    return pos + vel + torques


def _fill(bat: BatchCollector, payloads: list[bytes], crc_right: bool) -> list[bytes]:
    """Each row a frame of the drawn bytes; its alive counter never 15 (the codec gives no
    values for that), its CRC right or wrong."""
    frames = []
    for row, can_id in enumerate(bat.source_ids):
        length = bat.batch.length[row]
        body = bytearray(payloads[row][: length - 1])
        if body[-1] & 0x0F == 0x0F:
            body[-1] &= 0xF0
        crc = e2e_p01_crc(can_id, bytes(body))
        frame = bytes(body) + bytes([crc if crc_right else crc ^ 0x5A])
        bat.batch.put(row, frame)
        frames.append(frame)
    return frames


_payloads = st.lists(st.binary(min_size=64, max_size=64), min_size=24, max_size=24)


@settings(max_examples=150, deadline=None)
@given(
    payloads=_payloads,
    joints=st.sampled_from([0, 1, 3, 9, 16]),
    fd=st.booleans(),
    crc_right=st.booleans(),
)
def test_crc_and_decode_are_the_codecs(payloads, joints, fd, crc_right) -> None:
    bat = _collector(joints, fd)
    frames = _fill(bat, payloads, crc_right)
    for row, (can_id, frame) in enumerate(zip(bat.source_ids, frames, strict=True)):
        status = bat.codec.decode(can_id, frame).status
        assert status is (FrameStatus.OK if crc_right else FrameStatus.BAD_CRC)
        assert bat._kernel.crc_ok(row) == crc_right, (row, frame)
    if crc_right:  # the codec decodes only a frame whose CRC holds
        assert bat._kernel.values() == _expected_values(bat, frames)


@pytest.mark.parametrize("joints", [0, 1, 3, 16])
@pytest.mark.parametrize("fd", [True, False], ids=["fd", "classical"])
def test_every_single_bit_flip_fails_the_crc(joints: int, fd: bool) -> None:
    """Golden: the codec's own frames pass the kernel's CRC, and each of their single-bit
    flips fails it (CRC-8 detects every single-bit error), as the codec says."""
    bat = _collector(joints, fd)
    codec = bat.codec
    n = bat.n
    frames = [codec.encode_encoder(j, 0.1 * j, -0.2 * j, 0, j % 15) for j in range(n)]
    frames += list(d for _, d in codec.encode_torques([1.5] * n, 0, 3, fd=fd))
    for row, f in enumerate(frames):
        bat.batch.put(row, f)
        assert bat._kernel.crc_ok(row)
        for bit in range(8 * len(f)):
            b = bytearray(f)
            b[bit // 8] ^= 1 << (bit % 8)
            bat.batch.put(row, b)
            assert not bat._kernel.crc_ok(row), (row, bit)
            assert codec.decode(bat.source_ids[row], bytes(b)).status is FrameStatus.BAD_CRC
        bat.batch.put(row, f)
    assert bat._kernel.values() == _expected_values(bat, frames)


def test_the_kernel_is_built_and_chosen() -> None:
    """The build made the kernel (a source checkout run without pip install has none: then
    this fails, and compiled says why at start-up)."""
    assert load_kernel("rtdaemon.fieldbus._flush_kernel", "compiled") is not None
    assert load_kernel("rtdaemon.fieldbus._flush_kernel", "python") is None
    with pytest.raises(KernelError):
        load_kernel("rtdaemon.fieldbus._no_such_kernel", "compiled")


def test_a_clean_cycle_allocates_nothing_in_the_kernel() -> None:
    """Gather, flush and end of a clean cycle on the compiled path: nothing kept, and at no
    moment more than the few int objects of the Python counters (``accepted`` and the like)
    beyond what was allocated before: no array, list or tuple made per cycle. The numpy path
    peaks at several kB on the same cycles (numpy temporaries, scalars)."""
    import gc
    import tracemalloc

    codec = default_codec()
    n = codec.n_joints
    bat = BatchCollector(codec, n, fd=True, kernels="compiled")
    cycles = []
    for counter in range(15):
        frames = [
            (codec.encoder_ids[j], bytearray(codec.encode_encoder(j, 0.1 * j, 0.0, 0, counter)))
            for j in range(n)
        ]
        frames += [
            (i, bytearray(d)) for i, d in codec.encode_torques([1.0] * n, 0, counter, fd=True)
        ]
        cycles.append(frames)
    times = [float(k) for k in range(len(cycles[0]))]

    def cycle(k: int) -> None:
        bat.begin_cycle()
        for (can_id, data), t in zip(cycles[k % 15], times, strict=True):
            bat.gather(can_id, data, t)
        bat.flush()
        bat.end_cycle()

    for k in range(300):
        cycle(k)
    gc.collect()
    tracemalloc.start()
    try:
        for k in range(300, 315):
            cycle(k)
        tracemalloc.reset_peak()
        start = tracemalloc.get_traced_memory()[0]
        for k in range(315, 3315):
            cycle(k)
        now, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert bat.accepted == 3315 * len(times) and not bat.rejected
    assert now - start <= 64, now - start
    assert peak - start <= 512, peak - start
