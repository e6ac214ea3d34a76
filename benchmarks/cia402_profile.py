"""The cia402 profile's figures (README, "CiA 402 over CANopen"): the start-up against the
simulated drives on ``virtual``, and one PDO's decode cost through the compiled codec against
canopen's own (``PdoMap.on_message``, then each variable's ``.raw``).

    python benchmarks/cia402_profile.py
"""

import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "cia402"))  # Pair

from cia402rig import CONFIG, Pair  # noqa: E402

from rtdaemon.config import load_config  # noqa: E402


def per_call_us(f, n: int = 20000) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        f()
    return (time.perf_counter() - t0) / n * 1e6


def main() -> None:
    cfg = load_config(CONFIG)
    took = []
    for _ in range(3):
        p = Pair(cfg)
        t0 = time.perf_counter()
        report = p.fb.start()
        took.append(time.perf_counter() - t0)
        assert report.ok, report.why
        p.run(10)
        codec = p.fb._route[0x181][2]  # drive 1's position TPDO, as the cycle decodes it
        pdo = p.fb.drives[0].tpdo[1]  # the same PDO in canopen
        p.close()
    print(
        f"start-up, {cfg.n_joints} drives + DAQ on virtual: "
        f"{statistics.median(took) * 1e3:.0f} ms (median of 3)"
    )
    data = bytes(range(8))

    def canopen_way() -> tuple:
        pdo.on_message(0x181, bytearray(data), 0.0)
        return tuple(v.raw for v in pdo.map)

    ours = per_call_us(lambda: codec.decode(data))
    theirs = per_call_us(canopen_way)
    print(
        f"decode one position TPDO: compiled {ours:.2f} us, "
        f"canopen on_message + raw {theirs:.2f} us"
    )


if __name__ == "__main__":
    main()
