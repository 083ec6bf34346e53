"""`btms plant --bus-log` and `btms ecu --bus-log`: each node logs what it sends and receives.

The two node processes run on python-can's udp_multicast inside a private network namespace
(btms_hil.netns: only lo), the plant logging Vector ASC, the ECU Vector BLF.  Read back with
python-can and decoded with the DBC, each log must hold exactly the frames its node says it
sent (plant_summary.json frames_sent; the ECU's commands, one per ecu.csv row, with the
ecu.csv fan values), received frames only of the IDs the DBC addresses to that node, and the
commands the plant logged as received must be the ones the ECU logged as sent.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from _shared import budget, scaled_realtime_factor, slowdown

from btms_hil.hil import UDP_GROUP, read_csv
from btms_hil.netns import netns_argv, unavailable
from dbc.buslog import FORMATS
from dbc.codec import DEFAULT_DBC_PATH

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = f"""\
name: nodelog
cycle: udds
duration_s: 30
plant: {{initial_temp_c: 35.3, step_s: 0.01}}
controller: {{type: rule_based, v_max_mps: 24.0}}
rig: {{interface: udp_multicast, channel: "{UDP_GROUP}", realtime_factor: RTF}}
"""

#: inside the namespace: the ECU, once it is on the bus the plant, then SIGINT the ECU
INSIDE = r'''
import signal, subprocess, sys, time
from pathlib import Path
scn, d, slow = sys.argv[1], Path(sys.argv[2]), float(sys.argv[3])   # slow: tests/_shared.slowdown()
py = sys.executable
ecu = subprocess.Popen([py, "-m", "ecu_ctrl.node", scn, "--out", str(d / "ecu"), "--bus-log", str(d / "ecu.blf")])
end = time.monotonic() + 120 * slow
while not (d / "ecu" / "ecu.ready").exists():
    assert ecu.poll() is None and time.monotonic() < end, "ECU did not come up"
    time.sleep(0.05)
plant = subprocess.run([py, "-m", "plant_sim.node", scn, "--out", str(d / "plant"), "--bus-log",
                        str(d / "plant.asc")])
time.sleep(0.3 * slow)           # the plant's last frames reach the ECU
ecu.send_signal(signal.SIGINT)
sys.exit(plant.returncode or ecu.wait(60 * slow))
'''


@pytest.fixture(scope="module")
def nodes(tmp_path_factory):
    why = unavailable()
    if why:
        pytest.skip(why)
    d = tmp_path_factory.mktemp("nodelog")
    # 10x on the idle reference host, slower on a busier one
    (d / "s.yaml").write_text(SCENARIO.replace("RTF", str(scaled_realtime_factor(10.0))))
    (d / "inside.py").write_text(INSIDE)
    argv = [sys.executable, str(d / "inside.py"), str(d / "s.yaml"), str(d), str(slowdown())]
    r = subprocess.run(netns_argv(argv), cwd=ROOT, capture_output=True, text=True, timeout=budget(300))
    assert r.returncode == 0, r.stderr[-3000:]
    return d


def _frames(path: Path):
    db = cantools.database.load_file(str(DEFAULT_DBC_PATH))
    out = []
    for msg in can.LogReader(str(path)):
        m = db.get_message_by_frame_id(msg.arbitration_id)
        out.append((msg, m.name, m.decode(bytes(msg.data))))
    return db, out


def _receives(db, node: str) -> set[str]:
    return {m.name for m in db.messages if node in m.receivers}


@pytest.mark.slow
def test_plant_log_holds_what_the_plant_sent_and_only_its_own_ids_received(nodes):
    summary = json.loads((nodes / "plant" / "plant_summary.json").read_text())
    assert summary["finished"]
    assert summary["receive"]["rx"]["interface"] == "UdpMulticastBus"     # the logged bus, not the logger
    db, frames = _frames(nodes / "plant.asc")
    sent = Counter(name for msg, name, _ in frames if not msg.is_rx)
    received = Counter(name for msg, name, _ in frames if msg.is_rx)
    assert dict(sent) == summary["frames_sent"]
    assert received and set(received) <= _receives(db, "PLANT") and not set(sent) & set(received)
    # every command the plant's monitor judged is in the log (accepted + repeated + rejected)
    judged = {k: v for k, v in summary["receive"]["messages"]["ECU_FAN_COMMAND"].items() if k != "lost"}
    assert received["ECU_FAN_COMMAND"] == sum(judged.values())
    stamps = np.array([msg.timestamp for msg, _, _ in frames])
    assert stamps.max() - stamps.min() == pytest.approx(summary["wall_s"], abs=1.0)


@pytest.mark.slow
def test_ecu_log_holds_its_commands_as_in_its_csv_and_what_the_plant_sent(nodes):
    ecu = json.loads((nodes / "ecu" / "ecu_summary.json").read_text())
    plant = json.loads((nodes / "plant" / "plant_summary.json").read_text())
    csv = read_csv(nodes / "ecu" / "ecu.csv")
    db, frames = _frames(nodes / "ecu.blf")
    cmds = [(sig["ControlStep"], sig["FanVelocityCmd"]) for msg, name, sig in frames
            if not msg.is_rx and name == "ECU_FAN_COMMAND"]
    assert len(cmds) == ecu["commands_sent"] == len(csv["step"])
    assert [k for k, _ in cmds] == [int(k) % 65536 for k in csv["step"]]
    np.testing.assert_allclose([v for _, v in cmds], csv["fan_velocity_mps"], atol=0.005 + 1e-9)  # 0.01 m/s LSB
    received = Counter(name for msg, name, _ in frames if msg.is_rx)
    assert set(received) <= _receives(db, "ECU")
    # udp_multicast loops each frame back to every socket of the group, the sender's own too: the
    # DBC filter keeps the ECU's own IDs out of what it receives and logs
    sent = {name for msg, name, _ in frames if not msg.is_rx}
    assert sent == {"ECU_FAN_COMMAND", "ECU_STATUS", "ECU_DIAG"} and not sent & set(received)
    # the ECU listened throughout the plant's run: it logged every frame the plant sent to it
    for name in received:
        assert received[name] == plant["frames_sent"][name], name
    # the two logs agree: the commands the plant received are the ones the ECU sent
    _, pframes = _frames(nodes / "plant.asc")
    got = [(sig["ControlStep"], sig["FanVelocityCmd"]) for msg, name, sig in pframes
           if msg.is_rx and name == "ECU_FAN_COMMAND"]
    assert got and got == cmds[:len(got)] and len(cmds) - len(got) <= 2


@pytest.mark.parametrize("node", ["plant_sim.node", "ecu_ctrl.node"])
def test_a_bad_log_suffix_is_one_line_and_exit_2_before_anything_runs(node, tmp_path):
    (tmp_path / "s.yaml").write_text(SCENARIO.replace("RTF", "10"))
    r = subprocess.run([sys.executable, "-m", node, str(tmp_path / "s.yaml"), "--out", str(tmp_path / "o"),
                        "--bus-log", str(tmp_path / "bus.txt")], cwd=ROOT, capture_output=True, text=True,
                       timeout=budget(60))
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0
    assert "--bus-log: " in r.stderr and f"has no known log suffix (allowed: {', '.join(FORMATS)})" in r.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("node", ["plant_sim.node", "ecu_ctrl.node"])
def test_both_node_commands_take_the_shells_options_and_name_every_log_format(node):
    """One node shell (dbc.node_runtime.add_node_arguments): the same options on both nodes, and
    the --bus-log help names every format dbc.buslog.FORMATS knows, as btms hil's does."""
    r = subprocess.run([sys.executable, "-m", node, "--help"], cwd=ROOT, capture_output=True, text=True,
                       timeout=budget(60), env={**os.environ, "COLUMNS": "400"})
    assert r.returncode == 0
    for option in ("--out", "--rt-priority", "--cpu", "--secoc-key", "--channel", "--bus-log"):
        assert option in r.stdout, option
    bus_log_help = r.stdout.split("--bus-log PATH", 1)[1]
    assert all(f"{suffix} ({name})" in bus_log_help for suffix, name in FORMATS.items())
