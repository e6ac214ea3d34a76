"""The simulated EtherCAT line: the datagram codec byte for byte, and an independent pysoem
master (tests/ethercat/pysoem_probe.py, nothing of this project) that finds the 8 subdevices,
reads their identities (SII and CoE), maps their PDOs over CoE and brings them to OP."""

from __future__ import annotations

import json

import pytest

from sim_bus.ecat import datagram as dg
from sim_bus.ecat.network import DAQ_PRODUCT, DRIVE_PRODUCT, VENDOR_ID
from tests.ethercat.netns import CONFIG, SCENARIOS, run_in_netns

# ------------------------------------------------------------------ golden bytes


def test_encode_brd_golden() -> None:
    # SOEM's slave count: BRD adp 0 ado 0x0000 (TYPE), 2 data bytes
    got = dg.encode([dg.Datagram(dg.Cmd.BRD, 0x01, 0x0000, 0x0000, b"\x00\x00")])
    assert got.hex() == "0e10" + "0701" + "0000" + "0000" + "0200" + "0000" + "0000" + "0000"


def test_encode_two_datagrams_more_bit_and_logical_address() -> None:
    a = dg.Datagram(dg.Cmd.LRW, 0x05, 0x0000, 0x0001, b"\x0f\x00", wkc=0)
    b = dg.Datagram(dg.Cmd.FPRD, 0x06, 0x1001, 0x0130, b"\x00" * 2, wkc=3)
    got = dg.encode([a, b])
    assert got.hex() == (
        "1c10"  # 28 bytes of datagrams, type 1
        + "0c05"
        + "0000"
        + "0100"
        + "0280"
        + "0000"
        + "0f00"
        + "0000"  # M bit set
        + "0406"
        + "0110"
        + "3001"
        + "0200"
        + "0000"
        + "0000"
        + "0300"
    )
    assert a.logical_address == 0x00010000
    back = dg.decode(got)
    assert back == [a, b]


def test_walk_rejects_truncated_and_wrong_type() -> None:
    good = dg.encode([dg.Datagram(dg.Cmd.APRD, 0, 0, 0x10, b"\x00\x00")])
    with pytest.raises(dg.DatagramError):
        list(dg.walk(good[:-1]))
    bad_type = bytes([good[0], (good[1] & 0x0F) | 0x20]) + good[2:]
    with pytest.raises(dg.DatagramError):
        list(dg.walk(bad_type))
    with pytest.raises(dg.DatagramError):
        dg.encode([dg.Datagram(dg.Cmd.APRD, 0, 0, 0, b"\x00" * 2048)])


# ------------------------------------------------------------------ an independent master


@pytest.mark.netns
def test_independent_pysoem_master_reaches_op(tmp_path) -> None:
    script = f"""
"$PY" -m sim_bus --config {CONFIG} --scenario {SCENARIOS / "free_motion.yaml"} --out "$OUT/sim" \\
    2> "$OUT/sim.err" &
SIM=$!
sleep 4
"$PY" tests/ethercat/pysoem_probe.py ecat0 > "$OUT/probe.json"
echo "probe_rc=$?"
kill -TERM $SIM; wait $SIM; echo "sim_rc=$?"
"""
    p = run_in_netns(script, tmp_path)
    assert "probe_rc=0" in p.stdout, (p.stdout, p.stderr, (tmp_path / "sim.err").read_text())
    assert "sim_rc=0" in p.stdout
    probe = json.loads((tmp_path / "probe.json").read_text())
    assert probe["found"] == 8
    ids = [(s["man"], s["id"]) for s in probe["subdevices"]]
    assert ids == [(VENDOR_ID, DRIVE_PRODUCT)] * 7 + [(VENDOR_ID, DAQ_PRODUCT)]
    # over CoE too: 0x1018 subindices 1-4 (serials distinct), and complete access
    serials = [i[3] for i in probe["sdo_identity"]]
    assert len(set(serials)) == 8
    assert all(
        i[:2] == [VENDOR_ID, p_]
        for i, p_ in zip(probe["sdo_identity"], [DRIVE_PRODUCT] * 7 + [DAQ_PRODUCT], strict=True)
    )
    assert probe["sdo_identity_ca"][0].startswith("0400")  # subindex 0 = 4, padded to 16 bits
    # mapped from the CoE PDO assignment: drives 2 bytes out (controlword), 12 in; DAQ 30 in
    assert probe["sizes"] == [[2, 12]] * 7 + [[0, 30]]
    assert probe["expected_wkc"] == 7 * 3 + 1
    assert probe["preop"] and probe["safeop"] and probe["op"]
    assert set(probe["wkcs"]) <= {probe["expected_wkc"], -1}  # -1: a frame late on a busy VM
    assert probe["expected_wkc"] in probe["wkcs"]
    summary = json.loads((tmp_path / "sim" / "sim_summary.json").read_text())
    assert summary["ethercat"]["cycles"] > 100
