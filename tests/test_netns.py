"""udp_multicast between OS processes inside a private network namespace (btms_hil.netns).

Two processes inside the namespace - a sender of real PLANT_MEASUREMENTS frames
(the rig's codec) and a recorder - meet on the run's multicast group.  Proof that
nothing left the namespace: its only interface is lo, lo's transmit counter inside
rose by at least the frames sent, and the transmit counters of every host interface
other than lo rose by less than that (the frames were not sent there).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from _shared import budget, scaled_realtime_factor

from btms_hil.netns import netns_argv, run_group, unavailable

ROOT = Path(__file__).resolve().parents[1]
N_FRAMES = 3000

INSIDE = r'''
import json, subprocess, sys, time
from pathlib import Path
group, port, n, wait_s = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
def dev():     # /proc/net/dev is the reader's namespace (/sys/class/net would be the host's)
    rows = [l.split(":", 1) for l in Path("/proc/net/dev").read_text().splitlines()[2:]]
    return {name.strip(): int(v.split()[9]) for name, v in rows}
import os
assert os.environ.get("BTMS_NETNS") == "1"
links = sorted(dev())
tx = lambda: dev()["lo"]
END_ID = 0x7FF            # the sender's last frame: the recorder stops on it, not on an idle gap
recorder = subprocess.Popen([sys.executable, "-c", f"""
import can, sys
from dbc.bus import set_receive_buffer
bus = can.Bus(interface="udp_multicast", channel="{group}", port={port})
set_receive_buffer(bus, 4 << 20)     # the rig recorder's 4 MiB: seconds of frames if it is starved
print("ready", flush=True)
got = []
while True:
    m = bus.recv({wait_s})             # only a sender that died leaves it waiting this long
    if m is None or m.arbitration_id == {END_ID}:
        break
    got.append(int.from_bytes(m.data[:2], "little", signed=True))
bus.shutdown()
print(len(got), len(set(got)))
"""], stdout=subprocess.PIPE, text=True)
assert recorder.stdout.readline().strip() == "ready"
before = tx()
sender = subprocess.run([sys.executable, "-c", f"""
import can, time
from dbc.codec import Packer
bus = can.Bus(interface="udp_multicast", channel="{group}", port={port})
packer = Packer("PLANT")
for k in range({n}):
    frame = packer.pack("PLANT_MEASUREMENTS", ModuleTemp=25.0 + 0.01 * (k % 3000), InletAirTemp=25.0,
                        CellCurrent=10.0)
    bus.send(frame.to_message())
    if k % 10 == 9:
        time.sleep(0.01)       # ~1000 frames/s
bus.send(can.Message(arbitration_id={END_ID}, is_extended_id=False, data=b""))
bus.shutdown()
"""], capture_output=True, text=True)
received, distinct = map(int, recorder.communicate(timeout=2 * wait_s)[0].split())
print(json.dumps({"links": links, "lo_tx": tx() - before, "received": received, "distinct": distinct,
                  "sender_rc": sender.returncode, "sender_err": sender.stderr[-500:]}))
'''


def _host_tx() -> int:
    """Packets sent by the host's interfaces other than lo (/proc/net/dev: tx packets, column 10)."""
    rows = [line.split(":", 1) for line in Path("/proc/net/dev").read_text().splitlines()[2:]]
    return sum(int(v.split()[9]) for name, v in rows if name.strip() != "lo")


@pytest.fixture(scope="module")
def netns_ok():
    why = unavailable()
    if why:
        pytest.skip(why)


@pytest.mark.slow
def test_udp_multicast_between_processes_stays_in_the_namespace(netns_ok, tmp_path):
    script = tmp_path / "inside.py"
    script.write_text(INSIDE)
    group, port = run_group(str(tmp_path))
    host_before = _host_tx()
    wait_s = budget(20.0)
    r = subprocess.run(netns_argv([sys.executable, str(script), group, str(port), str(N_FRAMES), str(wait_s)]),
                       capture_output=True, text=True, timeout=budget(120) + 3 * wait_s, cwd=ROOT)
    host_sent = _host_tx() - host_before
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["sender_rc"] == 0, res["sender_err"]
    print(f"netns: {res['received']} of {N_FRAMES} frames received, lo tx +{res['lo_tx']}, "
          f"host interfaces tx +{host_sent}")
    assert res["links"] == ["lo"]
    assert res["received"] == N_FRAMES and res["distinct"] == N_FRAMES
    assert res["lo_tx"] >= N_FRAMES
    assert host_sent < N_FRAMES // 2


def test_run_groups_are_site_local_and_differ_per_run():
    groups = {run_group(f"run-{k}") for k in range(50)}
    assert len(groups) == 50
    for group, port in groups:
        a, b, c, d = map(int, group.split("."))
        assert a == 239 and 0 <= b <= 255 and 0 <= c <= 255 and 1 <= d <= 255
        assert 20000 <= port < 60000


@pytest.mark.slow
def test_hil_netns_runs_plant_and_ecu_as_two_processes_on_udp_multicast(tmp_path):
    """`btms hil --netns`, the host fallback without kernel CAN: plant and ECU are two OS
    processes on python-can's udp_multicast inside a private namespace (only lo), the
    launcher records the bus, and the run equals its MIL twin."""
    import json

    scn = tmp_path / "ns.yaml"
    rtf = scaled_realtime_factor(10.0)          # 10x on the idle reference host, slower on a busier one
    scn.write_text("name: ns\ncycle: udds\nduration_s: 20\nplant: {initial_temp_c: 35.3, step_s: 0.01}\n"
                   f"controller: {{type: pid, setpoint_c: 35.0}}\nrig: {{realtime_factor: {rtf}}}\n")
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "btms_hil.cli", "hil", str(scn), "--netns", "--out", str(out),
                        "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=budget(300))
    # exit 4: the run completed but its validity verdict says INVALID (a loaded host); the last line says why
    assert r.returncode in (0, 4), r.stderr[-2000:]
    verdict = json.loads((out / "summary.json").read_text())["validity"]
    assert r.stdout.strip().splitlines()[-1] == f"ns: {verdict['verdict']}"
    assert (r.returncode == 4) == (not verdict["valid"])
    assert (out / "report.md").read_text().splitlines()[0] == \
        "Plant and ECU ran as two OS processes on udp_multicast:239.74.163.2."
    rep = json.loads((out / "hil.json").read_text())
    assert rep["hil"]["plant_finished"] and rep["hil"]["cmd_rejects"] == 0 and rep["hil"]["meas_rejects"] == 0
    assert rep["comparison"]["max_abs_temp_diff_k"] < 0.02 and rep["bus_log_ok"], rep["bus_log_problems"]
    # by default each node runs on a CPU of its own where the launcher may use two (the last two)
    cpus = sorted(os.sched_getaffinity(0))
    plant_cpus = json.loads((out / "plant_summary.json").read_text())["cpus"]
    ecu_cpus = json.loads((out / "ecu_summary.json").read_text())["cpus"]
    if len(cpus) >= 2:
        assert (plant_cpus, ecu_cpus) == ([cpus[-1]], [cpus[-2]])
    else:
        assert plant_cpus == ecu_cpus == cpus


FILTER_INSIDE = r'''
import json, sys, time
import can
from dbc.bus import attach_udp_filter, can_filters_for, rx_stats, set_receive_buffer
group, port = sys.argv[1], int(sys.argv[2])
sender = can.Bus(interface="udp_multicast", channel=group, port=port)
def bus(**kw):
    return can.Bus(interface="udp_multicast", channel=group, port=port, **kw)
nodes = {}
for node in ("ECU", "PLANT"):
    b = bus(can_filters=can_filters_for(node))
    set_receive_buffer(b, 8 << 20)
    nodes[node] = (b, attach_udp_filter(b, can_filters_for(node)))
tap = bus()
set_receive_buffer(tap, 8 << 20)
for i in range(0x800):                       # every standard ID once
    sender.send(can.Message(arbitration_id=i, data=bytes([i & 0xFF] * 8), is_extended_id=False))
    if i % 64 == 63:
        time.sleep(0.005)
sender.send(can.Message(arbitration_id=0x110 | 0x1000000, data=bytes(8), is_extended_id=True))
sender.send(can.Message(arbitration_id=0x7A5, data=bytes(8), is_extended_id=False, timestamp=7))  # int: other layout
time.sleep(0.2)
def raw_ids(b):                              # what reached the socket: python-can's own filter bypassed
    ids = []
    while True:
        msg, _ = b._recv_internal(0.0)
        if msg is None:
            return ids
        ids.append([msg.arbitration_id, msg.is_extended_id])
print(json.dumps({"nodes": {n: {"attached": a, "ids": raw_ids(b), "rx": rx_stats(b).as_dict()}
                            for n, (b, a) in nodes.items()}, "tap": raw_ids(tap)}))
'''


@pytest.mark.slow
def test_udp_node_bus_drops_foreign_ids_in_the_kernel(netns_ok, tmp_path):
    """dbc.bus.attach_udp_filter: on udp_multicast a node's socket gets, of all 2048 standard IDs,
    exactly the ones the DBC addresses to it (the BPF filter reads python-can's msgpack layout in
    the kernel), a frame of another layout is passed up to python-can's own filter, an extended
    frame with a matching low part is dropped; an unfiltered tap gets everything."""
    from dbc.bus import can_filters_for

    script = tmp_path / "filter.py"
    script.write_text(FILTER_INSIDE)
    group, port = run_group(str(tmp_path))
    r = subprocess.run(netns_argv([sys.executable, str(script), group, str(port)]), capture_output=True, text=True,
                       timeout=budget(120), cwd=ROOT)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert len(res["tap"]) == 0x800 + 2
    for node, got in res["nodes"].items():
        wanted = sorted(f["can_id"] for f in can_filters_for(node))
        assert got["attached"] and got["rx"]["kernel_filter"] and got["rx"]["rcvbuf_bytes"] >= 8 << 20
        assert sorted(i for i, ext in got["ids"] if i != 0x7A5) == wanted, node
        assert [0x7A5, False] in got["ids"]          # unknown layout (int timestamp): passed up
        print(f"{node}: {len(got['ids'])} of {len(res['tap'])} frames reached the socket")


def test_netns_as_root_is_a_network_namespace_alone_where_sched_fifo_works(netns_ok):
    """Root gets ``unshare -n`` semantics (no user namespace): the payload may switch to
    SCHED_FIFO, so ``btms hil --netns --rt-priority N`` can run; anyone else gets a user
    namespace, where the kernel refuses it, and the launcher says so before starting."""
    from btms_hil import netns

    argv = netns.netns_argv(["true"])
    if os.geteuid() != 0:
        assert "--user" in argv and netns.rt_priority_problem()
        pytest.skip("not root: a user namespace, SCHED_FIFO refused (checked: the launcher says so)")
    assert "--user" not in argv and netns.rt_priority_problem() is None
    probe = ("import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(5)); "
             "print(os.sched_getscheduler(0) == os.SCHED_FIFO, open('/proc/net/dev').read().count(':'))")
    r = subprocess.run([sys.executable, "-m", "btms_hil.netns", "--", sys.executable, "-c", probe],
                       capture_output=True, text=True, timeout=budget(60))
    assert r.returncode == 0, r.stderr
    fifo, links = r.stdout.split()
    assert fifo == "True" and links == "1"          # FIFO granted, and lo is the only interface
