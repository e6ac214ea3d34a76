"""drivers.batch_codec: the batch CRC and values are the per-frame decoder's, for every row."""

import random
from pathlib import Path

import numpy as np
import pytest

from drivers import FrameCodec
from drivers.batch_codec import SourceBatch
from drivers.codec import default_codec
from drivers.frameset import compile_dbc_bytes
from drivers.frameset_gen import generate_dbc
from drivers.status import FrameStatus


class _Joint:
    torque_sensor_range_nm = 300.0
    gear_ratio = 100.0
    max_velocity_rad_s = 2.0
    position_min_rad = -2.9
    position_max_rad = 2.9


def _codecs():
    yield "dcra7", default_codec()
    for n in (1, 5, 16):
        text = generate_dbc(f"arm{n}", [_Joint()] * n)
        yield f"gen{n}", FrameCodec(compile_dbc_bytes(text.encode("ascii"), Path("<gen>")))
    big = [_Joint(), _Joint()]
    big[1] = type("Big", (_Joint,), {"torque_sensor_range_nm": 2000.0})()  # 0.1 Nm steps
    text = generate_dbc("big", big)
    yield "scaled", FrameCodec(compile_dbc_bytes(text.encode("ascii"), Path("<gen>")))


@pytest.mark.parametrize("fd", [True, False], ids=["fd", "classical"])
@pytest.mark.parametrize("name,codec", list(_codecs()))
def test_rows_check_and_decode_like_the_codec(name, codec, fd):
    rng = random.Random(f"{name}-{fd}")
    n = codec.n_joints
    ids = list(codec.encoder_ids) + ([codec.torque_fd_id] if fd else list(codec.torque_ids))
    batch = SourceBatch(codec, ids)
    for _ in range(300):
        frames = [
            codec.encode_encoder(
                j,
                rng.uniform(-50, 50),
                rng.uniform(-300, 300),
                rng.randrange(16),
                rng.randrange(15),
                allow_clipping=True,
            )
            for j in range(n)
        ]
        frames += [
            d
            for _, d in codec.encode_torques(
                [rng.uniform(-400, 400) for _ in range(n)],
                rng.randrange(16),
                rng.randrange(15),
                fd=fd,
                allow_clipping=True,
            )
        ]
        frames = [bytearray(f) for f in frames]
        for f in frames:
            if rng.random() < 0.3:  # any bit of any byte, the CRC byte too
                f[rng.randrange(len(f))] ^= 1 << rng.randrange(8)
        for row, f in enumerate(frames):
            batch.put(row, f)
        bad = batch.crc_bad().tolist()
        batch.decode()
        for row, f in enumerate(frames):
            ref = codec.decode(ids[row], f)
            assert bad[row] == (ref.status is FrameStatus.BAD_CRC), (row, ref)
            if ref.status is FrameStatus.OK:
                g = next(g for g in batch.groups if row in g.rows)
                assert tuple(g.values[row - g.rows.start].tolist()) == ref.values
                assert int(batch.trailer[row]) & 0x0F == ref.alive_counter
                assert int(batch.trailer[row]) >> 4 == ref.status_nibble


def test_groups_are_runs_of_one_layout():
    codec = default_codec()
    fd = SourceBatch(codec, list(codec.encoder_ids) + [codec.torque_fd_id])
    assert [g.rows for g in fd.groups] == [range(0, 7), range(7, 8)]
    classical = SourceBatch(codec, list(codec.encoder_ids) + list(codec.torque_ids))
    assert [g.rows for g in classical.groups] == [range(0, 7), range(7, 9), range(9, 10)]
    assert classical.width == 8 and fd.width == 16
    assert np.array_equal(classical.rows.shape, (10, 8))
