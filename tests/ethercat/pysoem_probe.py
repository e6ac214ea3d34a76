"""An independent EtherCAT master check: pysoem only, nothing of this project.

``python pysoem_probe.py IFNAME``: scan the network on IFNAME, print one JSON object with every
subdevice's name and identity, the mapped image sizes, the expected working counter, the
states reached (PRE-OP, SAFE-OP, OP) and 100 process-data cycles' working counters (frames
not back in time counted apart) and the inputs. Exit 0 when every step succeeded, 1
otherwise (the JSON says where it stopped).
"""

import json
import sys
import time

import pysoem


def main(ifname: str) -> int:
    out: dict = {"ifname": ifname}
    m = pysoem.Master()
    m.open(ifname)
    try:
        n = m.config_init()
        out["found"] = n
        if n <= 0:
            return done(out, 1)
        out["subdevices"] = [
            {"name": s.name, "man": s.man, "id": s.id, "rev": s.rev} for s in m.slaves
        ]
        out["preop"] = m.state_check(pysoem.PREOP_STATE, 50000) == pysoem.PREOP_STATE
        # the identity again, over CoE (object 0x1018), on every subdevice
        out["sdo_identity"] = [
            [int.from_bytes(s.sdo_read(0x1018, k), "little") for k in (1, 2, 3, 4)]
            for s in m.slaves
        ]
        out["sdo_identity_ca"] = [s.sdo_read(0x1018, 0, ca=True).hex() for s in m.slaves]
        out["iomap_bytes"] = m.config_map()
        out["expected_wkc"] = m.expected_wkc
        out["sizes"] = [[len(s.output), len(s.input)] for s in m.slaves]
        out["safeop"] = m.state_check(pysoem.SAFEOP_STATE, 50000) == pysoem.SAFEOP_STATE
        m.state = pysoem.OP_STATE
        m.write_state()
        for _ in range(200):
            m.send_processdata()
            m.receive_processdata(2000)
            if m.state_check(pysoem.OP_STATE, 5000) == pysoem.OP_STATE:
                break
        m.read_state()
        out["states"] = [s.state for s in m.slaves]
        out["op"] = all(s.state == pysoem.OP_STATE for s in m.slaves)
        wkcs = []
        for _ in range(100):
            m.send_processdata()
            wkcs.append(m.receive_processdata(2000))
            time.sleep(0.001)
        out["wkcs"] = sorted(set(wkcs))
        # a frame not back within 2 ms on a loaded VM is -1 (no frame): counted, not a failure;
        # any other working counter than the expected one is
        out["lost"] = wkcs.count(-1)
        out["inputs"] = [s.input.hex() for s in m.slaves]
        ok = out["op"] and out["preop"] and out["safeop"] and set(wkcs) <= {m.expected_wkc, -1}
        ok = ok and wkcs.count(m.expected_wkc) >= 50
        m.state = pysoem.INIT_STATE
        m.write_state()
        return done(out, 0 if ok else 1)
    finally:
        m.close()


def done(out: dict, rc: int) -> int:
    print(json.dumps(out))
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
