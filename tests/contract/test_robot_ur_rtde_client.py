"""The unmodified ur_rtde 1.6.5 client, in a plain script (its own process), against the UR simulator.

This is the simulator's side of the contract: what a user's own ur_rtde script sees, independent of the
station's driver. Each script prints one JSON object per step; the test asserts on them.
"""

from __future__ import annotations

import math

import pytest

from simulators.ur_controller import URControllerSim
from tests.contract.ur_fixtures import run_client_script, running_sim, ur_sim

pytestmark = [pytest.mark.xdist_group("ur-contract"), pytest.mark.timeout(120)]
__all__ = ["ur_sim"]

SCENARIO = r"""
import json, sys, time, socket, threading
import rtde_control, rtde_receive, rtde_io, dashboard_client

host = sys.argv[1]
control_port = int(sys.argv[2])

def out(step, **kw):
    print(json.dumps({"step": step, **kw}), flush=True)

def inject(doc):
    with socket.create_connection((host, control_port), timeout=3) as s:
        s.sendall((json.dumps(doc) + "\n").encode())
        return json.loads(s.makefile().readline())

r = rtde_receive.RTDEReceiveInterface(host, 125.0)
c = rtde_control.RTDEControlInterface(host, 125.0)
io = rtde_io.RTDEIOInterface(host)
out("connect", receive=r.isConnected(), control=c.isConnected(), running=c.isProgramRunning())

start = r.getActualTCPPose()
target = list(start); target[2] += 0.05; target[0] -= 0.03
ok = c.moveL(target, 0.25, 1.2)
time.sleep(0.2)
out("moveL", ok=ok, target=target, pose=r.getActualTCPPose())

q0 = r.getActualQ(); q1 = list(q0); q1[0] += 0.3
ok = c.moveJ(q1, 1.5, 6.0)
time.sleep(0.2)
out("moveJ", ok=ok, target=q1, q=r.getActualQ())

p0 = r.getActualTCPPose(); far = list(p0); far[0] += 0.2
ok = c.moveL(far, 0.1, 1.0, True)
time.sleep(0.3)
progress = c.getAsyncOperationProgress()
x_mid = r.getActualTCPPose()[0]
c.stopL(0.5)  # returns None in the Python binding
time.sleep(0.1)
out("async_stop", ok=ok, progress_running=progress, progress_after=c.getAsyncOperationProgress(),
    start_x=p0[0], mid_x=x_mid, end_x=r.getActualTCPPose()[0], target_x=far[0],
    speed=r.getActualTCPSpeed())

flange = r.getActualTCPPose()
ok = c.setTcp([0, 0, 0.15, 0, 0, 0])
time.sleep(0.2)
out("setTcp", ok=ok, offset=c.getTCPOffset(), flange=flange, tcp=r.getActualTCPPose(),
    fk=c.getForwardKinematics(), ik=c.getInverseKinematics(r.getActualTCPPose()), q=r.getActualQ())
c.setTcp([0, 0, 0, 0, 0, 0])

io.setStandardDigitalOut(3, True); time.sleep(0.2); bits_on = r.getActualDigitalOutputBits()
io.setStandardDigitalOut(3, False); time.sleep(0.2); bits_off = r.getActualDigitalOutputBits()
io.setSpeedSlider(0.5); time.sleep(0.2); fraction = r.getTargetSpeedFraction(); io.setSpeedSlider(1.0)
out("io", bits_on=bits_on, bits_off=bits_off, fraction=fraction)

c.disconnect()
ok_re = c.reconnect()
ok = c.moveJ(q0, 1.5, 6.0)
out("reconnect", reconnect=ok_re, moveJ=ok)

# a protective stop injected during a blocking moveL
p = r.getActualTCPPose(); tgt = list(p); tgt[1] += 0.15
timer = threading.Timer(0.4, inject, args=({"inject": "protective_stop"},)); timer.start()
ok = c.moveL(tgt, 0.1, 0.5)
time.sleep(0.2)
out("pstop", moveL=ok, protective=r.isProtectiveStopped(), safety_mode=r.getSafetyMode())
d = dashboard_client.DashboardClient(host); d.connect()
d.unlockProtectiveStop()
up = c.reuploadScript()
deadline = time.monotonic() + 5
while not c.isProgramRunning() and time.monotonic() < deadline:
    time.sleep(0.01)
ok = c.moveL(p, 0.25, 1.2)
out("recover", reupload=up, moveL=ok, protective=r.isProtectiveStopped())
d.disconnect()
c.stopScript()
import os; os._exit(0)
"""


def _by_step(docs: list[dict]) -> dict[str, dict]:
    return {d["step"]: d for d in docs}


def test_plain_ur_rtde_script_full_scenario(ur_sim: URControllerSim) -> None:
    rc, docs = run_client_script(SCENARIO, ur_sim.config.host, 90.0, str(ur_sim.port("control")))
    steps = _by_step(docs)
    assert rc == 0, docs
    assert steps["connect"] == {"step": "connect", "receive": True, "control": True, "running": True}

    mv = steps["moveL"]
    assert mv["ok"] is True
    assert max(abs(a - b) for a, b in zip(mv["pose"][:3], mv["target"][:3], strict=True)) < 1e-5  # 0.01 mm

    mj = steps["moveJ"]
    assert mj["ok"] is True
    assert max(abs(a - b) for a, b in zip(mj["q"], mj["target"], strict=True)) < 1e-6

    st = steps["async_stop"]
    assert st["ok"] is True
    assert st["progress_running"] >= 0 and st["progress_after"] < 0
    assert st["start_x"] < st["mid_x"] < st["end_x"] < st["target_x"] - 0.05  # stopped well short
    assert max(abs(v) for v in st["speed"]) < 1e-9

    tcp = steps["setTcp"]
    assert tcp["ok"] is True
    assert tcp["offset"] == pytest.approx([0, 0, 0.15, 0, 0, 0])
    moved = math.dist(tcp["tcp"][:3], tcp["flange"][:3])
    assert moved == pytest.approx(0.15, abs=1e-9)
    assert tcp["fk"] == pytest.approx(tcp["tcp"], abs=1e-9)
    assert tcp["ik"] == pytest.approx(tcp["q"], abs=1e-6)

    assert steps["io"] == {"step": "io", "bits_on": 8, "bits_off": 0, "fraction": 0.5}
    assert steps["reconnect"] == {"step": "reconnect", "reconnect": True, "moveJ": True}

    ps = steps["pstop"]
    assert ps["moveL"] is False and ps["protective"] is True and ps["safety_mode"] == 3
    rec = steps["recover"]
    assert rec["reupload"] is True and rec["moveL"] is True and rec["protective"] is False


UPPER_RANGE = r"""
import json, sys, os
import rtde_control, rtde_receive
host = sys.argv[1]
flags = rtde_control.RTDEControlInterface.Flags
upper = flags.FLAG_UPLOAD_SCRIPT | flags.FLAG_UPPER_RANGE_REGISTERS
c = rtde_control.RTDEControlInterface(host, 125.0, upper)
r = rtde_receive.RTDEReceiveInterface(host, 125.0, [], False, True)
q = r.getActualQ(); q2 = list(q); q2[5] += 0.2
ok = c.moveJ(q2, 1.0, 2.0)
# the receive stream may deliver the final state a few cycles after moveJ returns (a loaded machine)
import time
deadline = time.monotonic() + 2.0
qa = r.getActualQ()
while max(abs(a - b) for a, b in zip(qa, q2)) > 1e-6 and time.monotonic() < deadline:
    time.sleep(0.01)
    qa = r.getActualQ()
print(json.dumps({"moveJ": ok, "q": qa, "target": q2}), flush=True)
second = None
try:
    rtde_control.RTDEControlInterface(host, 125.0)
except RuntimeError as exc:
    second = str(exc)
print(json.dumps({"second": second}), flush=True)
os._exit(0)
"""


def test_upper_range_registers_and_input_ownership() -> None:
    with running_sim(version=(5, 15, 0, 0)) as sim:
        rc, docs = run_client_script(UPPER_RANGE, sim.config.host, 60.0)
        assert rc == 0, docs
        assert docs[0]["moveJ"] is True
        assert docs[0]["q"] == pytest.approx(docs[0]["target"], abs=1e-6)
        assert sim.program is not None and sim.program.int_register_offset == 24
        # a second control interface finds the input registers owned by the first: IN_USE
        assert docs[1]["second"] is not None and "in use" in docs[1]["second"].lower()


CB3 = r"""
import json, sys, time, os
import rtde_receive
r = rtde_receive.RTDEReceiveInterface(sys.argv[1])
seen = set(); t0 = time.monotonic()
while time.monotonic() - t0 < 1.0:
    seen.add(r.getTimestamp()); time.sleep(0.0005)
print(json.dumps({"states_per_s": len(seen)}), flush=True)
os._exit(0)
"""


def test_cb3_version_streams_at_125_hz() -> None:
    with running_sim(version=(3, 15, 0, 0)) as sim:
        rc, docs = run_client_script(CB3, sim.config.host, 30.0)
        assert rc == 0
        assert 80 <= docs[0]["states_per_s"] <= 130


PATH_AND_QUERIES = r"""
import sys, json, os, time
import rtde_control, rtde_receive
h = sys.argv[1]
r = rtde_receive.RTDEReceiveInterface(h, 125.0)
c = rtde_control.RTDEControlInterface(h, 125.0)
p = r.getActualTCPPose()
w1 = list(p); w1[0] += 0.05
w2 = list(w1); w2[1] += 0.05
ok = c.moveL([w1 + [0.25, 1.2, 0.0], w2 + [0.25, 1.2, 0.0]])
time.sleep(0.2)  # the receive stream is a separate connection: let it catch up
print(json.dumps({"ok": ok, "pose": r.getActualTCPPose(), "w2": w2}), flush=True)
c.setPayload(1.5, [0, 0, 0.05])
time.sleep(0.2)
print(json.dumps({"payload": r.getPayload(), "steady": c.isSteady(),
                  "pose_trans": c.poseTrans(p, [0, 0, 0.1, 0, 0, 0]), "p": p}), flush=True)
os._exit(0)
"""


def test_path_move_payload_and_script_queries() -> None:
    with running_sim() as sim:
        rc, docs = run_client_script(PATH_AND_QUERIES, sim.config.host, 60.0)
        assert rc == 0, docs
        path, queries = docs
        assert path["ok"] is True
        # the client writes the waypoints into the script text with rounded digits: 1e-6 m
        assert max(abs(a - b) for a, b in zip(path["pose"][:3], path["w2"][:3], strict=True)) < 1e-6
        assert sim.program is not None and len(sim.program.path) == 2
        assert queries["payload"] == pytest.approx(1.5) and queries["steady"] is True
        # tool pointing down: 0.1 m along tool z is 0.1 m down in base
        assert queries["pose_trans"][2] == pytest.approx(queries["p"][2] - 0.1, abs=1e-9)


CONSTRUCT_ONLY = r"""
import sys, os
import rtde_control, rtde_receive, rtde_io
h = sys.argv[1]
c = rtde_control.RTDEControlInterface(h)
r = rtde_receive.RTDEReceiveInterface(h)
io = rtde_io.RTDEIOInterface(h)
os._exit(0)
"""


def _regs(kind: str, first: int, last: int) -> list[str]:
    return [f"input_{kind}_register_{i}" for i in range(first, last + 1)]


def test_the_pinned_client_sets_up_exactly_the_recipes_of_the_protocol_notes() -> None:
    """Fails when a different ur_rtde wheel changes the O / I sequence the simulator was built for."""
    with running_sim() as sim:
        rc, _ = run_client_script(CONSTRUCT_ONLY, sim.config.host, 60.0)
        assert rc == 0
        by_conn: dict[int, list[tuple[str, list[str]]]] = {}
        for conn, request, names in sim.setup_log:
            by_conn.setdefault(conn, []).append((request, names))
    control, receive, io = by_conn[1], by_conn[2], by_conn[3]
    out = control[0]
    assert out[0] == "O" and len(out[1]) == 13 and out[1][0] == "timestamp"
    assert out[1][4:7] == ["output_int_register_0", "output_int_register_1", "output_int_register_2"]
    inputs = [names for request, names in control[1:] if request == "I"]
    assert len(inputs) == 23
    assert inputs[0] == ["input_int_register_0", *_regs("double", 0, 7), "input_int_register_1"]
    assert inputs[3] == ["input_int_register_0"]
    assert inputs[18] == ["input_int_register_0", "input_double_register_0", "input_int_register_1"]
    assert inputs[22] == ["input_int_register_0", "external_force_torque"]
    assert receive[0][0] == "O" and len(receive[0][1]) == 58 and len(receive) == 1
    assert [request for request, _ in io] == ["I"] * 16
    assert io[1][1] == ["input_int_register_23", "standard_digital_output_mask", "standard_digital_output"]
