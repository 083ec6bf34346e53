"""XCP on CAN for the ECU (issue 18 item 2): the slave against a minimal master written from
ASAM MCD-1 XCP part 2 (raw packets), the A2L read back with pya2ldb, and the shipped pyxcp
example against a live ECU and the real plant on python-can's virtual bus."""
from __future__ import annotations

import importlib.util
import math
import struct
import time
from pathlib import Path

import pytest
from _shared import budget
from test_rig_virtual import node_file, rig, trip_csv_for, write_scenario  # noqa: F401

from btms_hil.scenario import load_scenario
from ecu_ctrl.node import EcuNode, build_application
from ecu_ctrl.rule_based import RuleBasedController
from ecu_ctrl.xcp_slave import XcpSlave
from plant_sim.node import build_node

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "xcp_calibrate.py"


def _key(seed: bytes) -> bytes:
    """docs/diagnostics.md's algorithm, written out here (not imported)."""
    s = int.from_bytes(seed, "big")
    return ((((s << 5) | (s >> 27)) & 0xFFFFFFFF) ^ 0x42544D53).to_bytes(4, "big")


class _App:
    def __init__(self):
        self.controller, self.fallback = RuleBasedController(on_temp_c=35.0, off_temp_c=33.0), None


def _f32(x: float) -> bytes:
    return struct.pack("<f", x)


def test_minimal_master_from_the_standard():
    app = _App()
    sl = XcpSlave(app)
    assert sl.handle(b"\xfd") is None                             # not connected: silent
    res = sl.handle(b"\xff\x00")                                  # CONNECT normal
    pid, resource, comm, cto, dto, plv, tlv = struct.unpack("<BBBBHBB", res)
    assert (pid, resource & 0x01, comm & 0x01, cto, dto) == (0xFF, 1, 0, 8, 8)   # CAL/PAG, Intel
    assert sl.handle(b"\xfd")[2] == 0x01                          # GET_STATUS: CAL/PAG protected
    sl.update({"turnaround_s": 0.25, "iterations": 7})
    res = sl.handle(b"\xf4\x04\x00\x00" + struct.pack("<I", 0x00010008))   # SHORT_UPLOAD turnaround
    assert res[0] == 0xFF and struct.unpack("<f", res[1:5])[0] == 0.25
    assert sl.handle(b"\xf6\x00\x00\x00" + struct.pack("<I", 0x00020000)) == b"\xff"   # SET_MTA on-temp
    assert sl.handle(b"\xf0\x04" + _f32(34.0)) == b"\xfe\x25"     # DOWNLOAD while locked: ACCESS_LOCKED
    seed = sl.handle(b"\xf8\x00\x01")                             # GET_SEED CAL/PAG
    assert seed[:2] == b"\xff\x04"
    assert sl.handle(b"\xf7\x04" + _key(seed[2:6])) == b"\xff\x00"   # UNLOCK: nothing protected now
    assert sl.handle(b"\xf0\x04" + _f32(34.0)) == b"\xff"
    assert app.controller.on_temp_c == 35.0                       # staged, not yet in the controller
    assert sl.apply_pending() == [("thermostat_on_temp_c", 35.0, 34.0)] and app.controller.on_temp_c == 34.0
    sl.handle(b"\xf6\x00\x00\x00" + struct.pack("<I", 0x00020000))
    assert sl.handle(b"\xf0\x04" + _f32(80.5)) == b"\xfe\x22"     # above the registry's 80 C: OUT_OF_RANGE
    assert sl.handle(b"\xf0\x04" + _f32(32.0)) == b"\xfe\x22"     # below off (33 C): refused too
    assert sl.handle(b"\xf0\x04" + _f32(80.0)) == b"\xff"         # the limit itself is allowed
    assert sl.handle(b"\xf0\x02\x00\x00") == b"\xfe\x24"          # half a parameter: ACCESS_DENIED
    sl.handle(b"\xf6\x00\x00\x00" + struct.pack("<I", 0x00020008))
    assert sl.handle(b"\xf0\x04" + _f32(150.01)) == b"\xfe\x22"   # v_max above the DBC's 150 m/s
    assert sl.handle(b"\xf5\x04") == b"\xff" + _f32(24.0)         # UPLOAD at the MTA: v_max unchanged
    assert sl.handle(b"\x01") == b"\xfe\x20"                      # unknown command
    sl.handle(b"\xfe")
    sl.handle(b"\xff\x00")
    seed = sl.handle(b"\xf8\x00\x01")
    assert sl.handle(b"\xf7\x04" + bytes(b ^ 1 for b in _key(seed[2:6]))) == b"\xfe\x25"   # wrong key
    assert sl.handle(b"\xfd") is None                             # ... ends the session


def test_a2l_read_by_pya2ldb_matches_what_the_slave_enforces(tmp_path):
    spec = importlib.util.spec_from_file_location("xcp_calibrate", EXAMPLE)
    ex = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ex)
    pytest.importorskip("pya2l")
    from ecu_ctrl.xcp_slave import a2l_text

    sl = XcpSlave(_App())
    path = tmp_path / "ecu.a2l"
    path.write_text(a2l_text(sl, cmd_id=0x7F0, res_id=0x7F1))
    meas, cals, ids = ex.read_a2l(path)
    assert ids == (0x7F0, 0x7F1)
    from test_xcp_uds_vcan import a2l_objects  # the VM test's reader sees the same
    assert a2l_objects(path) == (meas, cals, ids)
    assert ex.read_a2l(path) == (meas, cals, ids)                 # again: pya2ldb's database, reopened
    assert {"cost", "iterations", "turnaround_s", "preview_current_a", "controller_mode"} <= set(meas)
    assert set(cals) == {"thermostat_on_temp_c", "thermostat_off_temp_c", "thermostat_v_max_mps"}
    sl.handle(b"\xff\x00")
    seed = sl.handle(b"\xf8\x00\x01")
    sl.handle(b"\xf7\x04" + _key(seed[2:6]))
    for name in ("thermostat_off_temp_c", "thermostat_v_max_mps"):   # on-temp (35) stays above off
        addr, fmt, lo, hi = cals[name]
        for value, ok in ((hi + 0.01, False), (lo - 0.01, False), (min(hi, 34.0), True)):
            sl.handle(b"\xf6\x00\x00\x00" + struct.pack("<I", addr))
            assert (sl.handle(b"\xf0\x04" + struct.pack(fmt, value)) == b"\xff") is ok, (name, value)


def _thermostat_samples(rows) -> set[float]:
    """Plant times of the samples the thermostat commanded: a loaded host times measurements out
    now and then, and those samples command the degraded mode's fan, not the thermostat's."""
    return {r["plant_time_s"] for r in rows if r["meas_valid"] and not r["degraded"] and not r["fallback"]}


def test_pyxcp_example_calibrates_the_running_ecu(tmp_path, rig):  # noqa: F811
    """The shipped example (pyxcp master, A2L via pya2ldb) against the ECU node and the real
    plant: it reads cost and turnaround by polling and by a DAQ list, lowers the thermostat's
    on-temperature from 35 to 33.5 C while the module is at ~34 C with the fan off, and the
    ECU's next command is the fan at v_max; an on-temperature of 95 C (above the A2L's 80) is
    refused and changes nothing."""
    pytest.importorskip("pyxcp")
    pytest.importorskip("pya2l")
    spec = importlib.util.spec_from_file_location("xcp_calibrate", EXAMPLE)
    ex = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ex)
    scn = load_scenario(write_scenario(tmp_path, duration_s=120.0, initial_temp_c=34.0))
    f = node_file(scn, rig)
    ecu = EcuNode(rig.bus(), build_application(f, trip_csv_for(scn, tmp_path)), realtime_factor=scn.rig.realtime_factor,
                  out_dir=tmp_path / "ecu")
    objects = ex.read_a2l(tmp_path / "ecu" / "ecu.a2l")            # written when the node attached XCP
    plant = build_node(f, rig.bus(), out_dir=tmp_path / "plant")
    rig.start(ecu.run)
    assert ecu.ready.wait(budget(10))
    rig.start(plant.run)
    rtf = scn.rig.realtime_factor
    time.sleep(4.0 / rtf)                                           # ~4 s of plant time, fan off
    res = ex.run(rig.bus(), objects, on_temp_c=33.5, bad_on_temp_c=95.0, reads=3, period_s=0.15, daq_after=2,
                 sample_s=1.0 / rtf)
    time.sleep(5.0 / rtf)
    reads = res["reads"]
    assert all(math.isfinite(r["turnaround_s"]) and 0 < r["turnaround_s"] < 1 for r in reads)
    assert reads[0]["plant_time_s"] < reads[-1]["plant_time_s"]    # live values, one sample apart or more
    assert (res["on_temp_before_c"], res["on_temp_after_c"], res["on_temp_final_c"]) == (35.0, 33.5, 33.5)
    assert "OUT_OF_RANGE" in res["bad_write"]                      # ERR 0x22
    ev = [r for r in ecu.events.rows if r["source"] == "XCP"]
    assert [r["event"] for r in ev] == ["calibration", "calibration_refused"]
    assert ev[0]["detail"] == "thermostat_on_temp_c: 35 -> 33.5" and "95" in ev[1]["detail"]
    t_cal = ev[0]["plant_time_s"]
    rows = ecu.rows
    normal = _thermostat_samples(rows)
    before = [r for r in rows if r["plant_time_s"] < t_cal and r["plant_time_s"] in normal]
    after = [r for r in rows if r["plant_time_s"] > t_cal and r["plant_time_s"] in normal]
    assert before and after and all(33.5 < r["module_temp_c"] < 35.0 for r in before[-1:] + after[:1])
    assert all(r["fan_velocity_mps"] == 0.0 for r in before[1:])   # 34 C < 35 C: the thermostat is off
    assert after[0]["fan_velocity_mps"] == pytest.approx(24.0)     # the next sample follows 33.5 C
    # the DAQ list (pyxcp's DAQ on the sample event): one row per ECU sample from the connect on,
    # each that sample's values (float32), the commands switching at the write as above
    daq = res["daq"]
    by_t = {r["plant_time_s"]: r for r in rows}
    times = [r["plant_time_s"] for r in rows]                       # a run of the ECU's samples, none left out
    assert len(daq) >= 3 and [d["plant_time_s"] for d in daq] == times[times.index(daq[0]["plant_time_s"]):][:len(daq)]
    for d in daq:
        r = by_t[d["plant_time_s"]]
        assert d["fan_velocity_mps"] == pytest.approx(r["fan_velocity_mps"], abs=1e-5)
        assert d["module_temp_c"] == pytest.approx(r["module_temp_c"], abs=1e-5)
        assert math.isnan(d["cost"]) and 0 < d["turnaround_s"] < 1
    daq_normal = [d for d in daq if d["plant_time_s"] in normal]
    assert [d["fan_velocity_mps"] > 0 for d in daq_normal] == [d["plant_time_s"] > t_cal for d in daq_normal]
    assert sum(d["plant_time_s"] > t_cal for d in daq) >= 2


@pytest.mark.parametrize("backend", ["c", "python"])
def test_nmpc_weight_written_online_gives_the_solution_of_that_weight(backend):
    """w1 (lam) written over XCP into a running fast NMPC: its next solve equals a solver built
    from scratch with that weight (independent construction), and differs from the old one."""
    import numpy as np

    from ecu_ctrl.control_model import ControlModelParams
    from ecu_ctrl.fast_nmpc import FastNmpc
    from ecu_ctrl.nmpc_config import NmpcConfig
    from ecu_ctrl.xcp_slave import NMPC_BASE

    cfg = NmpcConfig(horizon=20, lam=10.0, gam=0.001, v_max_mps=24.0, solver="fast")
    try:
        ctrl = FastNmpc(cfg, ControlModelParams(), backend=backend)
    except RuntimeError as exc:                                   # no C compiler here
        pytest.skip(str(exc))
    app = _App()
    app.controller = ctrl
    sl = XcpSlave(app)
    cur = np.linspace(20.0, 80.0, 20)
    old = ctrl.solve(38.0, 25.0, cur)
    sl.handle(b"\xff\x00")
    seed = sl.handle(b"\xf8\x00\x01")
    sl.handle(b"\xf7\x04" + _key(seed[2:6]))
    sl.handle(b"\xf6\x00\x00\x00" + struct.pack("<I", NMPC_BASE))
    assert sl.handle(b"\xf0\x04" + _f32(-1.0)) == b"\xfe\x22"     # below the registry's 0: refused
    assert sl.handle(b"\xf0\x04" + _f32(0.5)) == b"\xff"
    assert sl.apply_pending() == [("nmpc_lam", 10.0, 0.5)]
    ctrl.reset()
    new = ctrl.solve(38.0, 25.0, cur)
    ref = FastNmpc(NmpcConfig(horizon=20, lam=0.5, gam=0.001, v_max_mps=24.0, solver="fast"),
                   ControlModelParams(), backend=backend).solve(38.0, 25.0, cur)
    assert np.array_equal(new.u_plan, ref.u_plan) and new.cost == ref.cost
    assert not np.allclose(new.u_plan, old.u_plan)


def test_daq_list_from_the_standard_sends_one_sample_per_event():
    """Dynamic DAQ written from ASAM MCD-1 XCP part 2 (raw packets): one list, two ODTs
    (plant_time_s + the low word of controller_mode, then fan_velocity_mps), event 0 = the
    controller sample, a prescaler of 2; every DTO of an event carries that sample's values."""
    sl = XcpSlave(_App(), sample_s=1.0)
    res = sl.handle(b"\xff\x00")
    assert res[1] & 0x04                                          # CONNECT: the DAQ resource
    res = sl.handle(b"\xda")                                      # GET_DAQ_PROCESSOR_INFO
    props, max_daq, max_ev, min_daq, key = struct.unpack("<BHHBB", res[1:8])
    assert (props & 0x01, max_ev, min_daq, key >> 6) == (1, 1, 0, 0)   # dynamic, 1 event, absolute ODT PIDs
    res = sl.handle(b"\xd7\x00\x00\x00")                          # GET_DAQ_EVENT_INFO 0
    assert res[1] & 0x04 and (res[4], res[5]) == (10, 8)          # DAQ; 10 x 100 ms (unit 8): the 1 s sample
    assert sl.handle(b"\xf5" + bytes((res[3],))) == b"\xff" + b"sample"   # its name by UPLOAD
    assert sl.handle(b"\xd6") == b"\xff"                          # FREE_DAQ
    assert sl.handle(b"\xd4\x00\x00\x00\x02") == b"\xfe\x29"      # ALLOC_ODT before ALLOC_DAQ: sequence
    assert sl.handle(b"\xd5\x00\x09\x00") == b"\xfe\x30"          # 9 lists: memory overflow
    assert sl.handle(b"\xd5\x00\x01\x00") == b"\xff"              # ALLOC_DAQ 1
    assert sl.handle(b"\xd4\x00\x00\x00\x02") == b"\xff"          # ALLOC_ODT list 0: 2
    assert sl.handle(b"\xd5\x00\x01\x00") == b"\xfe\x29"          # ALLOC_DAQ after ALLOC_ODT: sequence
    assert sl.handle(b"\xd3\x00\x00\x00\x00\x02") == b"\xff"      # ALLOC_ODT_ENTRY 0/0: 2
    assert sl.handle(b"\xd3\x00\x00\x00\x01\x01") == b"\xff"      # 0/1: 1
    assert sl.handle(b"\xe2\x00\x00\x00\x00\x00") == b"\xff"      # SET_DAQ_PTR 0/0/0
    write = b"\xe1\xff\x04\x00"
    assert sl.handle(write + struct.pack("<I", 0x0001001C)) == b"\xff"   # plant_time_s
    assert sl.handle(write + struct.pack("<I", 0x00010018)) == b"\xfe\x22"   # 8 bytes: more than one DTO's 7
    assert sl.handle(b"\xe1\xff\x02\x00" + struct.pack("<I", 0x00010010)) == b"\xff"   # controller_mode, low word
    assert sl.handle(b"\xe1\xff\x01\x00" + struct.pack("<I", 0x00010014)) == b"\xfe\x22"   # entry 3: not allocated
    sl.handle(b"\xe2\x00\x00\x00\x01\x00")
    assert sl.handle(write + struct.pack("<I", 0x00030000)) == b"\xfe\x24"   # not memory of this ECU
    assert sl.handle(write + struct.pack("<I", 0x00010014)) == b"\xff"   # fan_velocity_mps
    assert sl.handle(b"\xe0\x10\x00\x00\x00\x00\x02\x00") == b"\xfe\x27"   # timestamp mode: not supported
    assert sl.handle(b"\xe0\x00\x00\x00\x00\x00\x02\x00") == b"\xff"   # SET_DAQ_LIST_MODE event 0, prescaler 2
    assert sl.handle(b"\xde\x02\x00\x00") == b"\xff\x00"          # START_STOP_DAQ_LIST select: first PID 0
    assert sl.update({"plant_time_s": 1.0}) == []                 # selected, not started
    assert sl.handle(b"\xdd\x01") == b"\xff"                      # START_STOP_SYNCH start selected
    assert sl.handle(b"\xfd")[1] & 0x40                           # GET_STATUS: DAQ running
    assert sl.handle(b"\xe2\x00\x00\x00\x00\x00") == b"\xfe\x23"  # reconfiguring a running list: DAQ_ACTIVE
    sent = []
    for k in range(2, 7):
        sent.append(sl.update({"plant_time_s": float(k), "controller_mode": k % 3, "fan_velocity_mps": 2.0 * k}))
    assert [len(d) for d in sent] == [2, 0, 2, 0, 2]             # prescaler 2: every other sample
    for k, dtos in zip(range(2, 7), sent):
        if dtos:
            assert dtos[0] == b"\x00" + struct.pack("<fH", k, k % 3)     # PID 0: ODT 0, one sample
            assert dtos[1] == b"\x01" + struct.pack("<f", 2.0 * k)
    assert sl.handle(b"\xdd\x00") == b"\xff" and sl.update({"plant_time_s": 9.0}) == []   # stop all
    assert not sl.handle(b"\xfd")[1] & 0x40


def test_view_xcp_panel_measures_and_calibrates_the_running_ecu(tmp_path, rig):  # noqa: F811
    """The live view's XCP panel (btms_hil.xcp_panel, its own bus) against the ECU node and the
    real plant: its tiles show the ECU's turnaround; the page's spinner + button write the
    on-temperature (35 -> 33.5 C at ~34 C, fan off) and the ECU's next sample commands v_max;
    95 C (the spinner's high is the A2L's 80) is refused and the page says so."""
    pytest.importorskip("bokeh")
    from bokeh.document import Document
    from bokeh.events import ButtonClick
    from bokeh.models import Div

    from btms_hil.view import ViewState, build_document
    from btms_hil.xcp_panel import XcpPanel

    scn = load_scenario(write_scenario(tmp_path, duration_s=120.0, initial_temp_c=34.0))
    f = node_file(scn, rig)
    ecu = EcuNode(rig.bus(), build_application(f, trip_csv_for(scn, tmp_path)), realtime_factor=scn.rig.realtime_factor)
    plant = build_node(f, rig.bus())
    rig.start(ecu.run)
    assert ecu.ready.wait(budget(10))
    rig.start(plant.run)
    panel = XcpPanel(rig.bus(), poll_s=0.05).start()
    try:
        doc = Document()
        build_document(doc, ViewState(scn.rig.realtime_factor, source="test"), xcp=panel)
        spin, button = doc.select_one({"name": "xcp-cal-value"}), doc.select_one({"name": "xcp-write"})
        assert (spin.low, spin.high) == (-40.0, 80.0)                 # the A2L's limits
        deadline = time.monotonic() + budget(5)
        while panel.latest.get("plant_time_s", 0) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        turnarounds = {struct.unpack("<f", struct.pack("<f", r["turnaround_s"]))[0] for r in ecu.rows}
        assert panel.latest["turnaround_s"] in turnarounds            # a sample's value (float32)
        spin.value = 33.5
        button._trigger_event(ButtonClick(button))                    # what the browser's click does
        assert "written" in panel.verdict
        spin.value = 95.0
        button._trigger_event(ButtonClick(button))
        assert "refused: ERR_OUT_OF_RANGE" in panel.verdict
        time.sleep(3.0 / scn.rig.realtime_factor)                     # three samples
        deadline = time.monotonic() + budget(2)
        while panel.latest.get("thermostat_on_temp_c") != 33.5 and time.monotonic() < deadline:
            time.sleep(0.05)
        html = "".join(m.text for m in doc.select({"type": Div}))
    finally:
        panel.stop()
    assert 'id="xcp-turnaround-ms"' in html and "refused: ERR_OUT_OF_RANGE" in html
    ev = [r for r in ecu.events.rows if r["source"] == "XCP"]
    assert [r["event"] for r in ev] == ["calibration", "calibration_refused"]
    t_cal = ev[0]["plant_time_s"]
    normal = _thermostat_samples(ecu.rows)
    after = [r for r in ecu.rows if r["plant_time_s"] > t_cal and r["plant_time_s"] in normal]
    assert all(r["fan_velocity_mps"] == 0.0 for r in ecu.rows[1:] if r["plant_time_s"] < t_cal
               and r["plant_time_s"] in normal)
    assert after and after[0]["fan_velocity_mps"] == pytest.approx(24.0)


def test_xcp_panel_bad_input_is_one_line_exit_2(tmp_path, capsys):
    pytest.importorskip("bokeh")
    from btms_hil.hil import main as hil
    from btms_hil.view import main as view

    log = tmp_path / "bus.log"
    log.write_text("")
    assert view([str(log), "--xcp", "--port", "0"]) == 2
    assert "--xcp: a replay has no ECU to talk to (allowed: --xcp on a live bus)" in capsys.readouterr().err
    assert hil([str(write_scenario(tmp_path)), "--in-process", "--xcp", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "--xcp: the view's XCP panel (allowed: with --view)" in err and not (tmp_path / "run").exists()
