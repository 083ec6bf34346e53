"""UDS diagnostics of the ECU (issue 18 item 3): the fault memory's ISO 14229-1 status bits, the
services through a real udsoncan client over can-isotp on python-can's virtual bus, the ECU
node's live server during a run (timeout and E2E DTCs, live temperatures, a fan test the
plant applies), its non-volatile image, and the documented table (docs/diagnostics.md)."""
from __future__ import annotations

import json
import re
import struct
import time
from pathlib import Path

import can
import pytest
from _shared import budget, pace, scaled_realtime_factor

pytest.importorskip("udsoncan")
pytest.importorskip("isotp")

import udsoncan.exceptions as ue  # noqa: E402
from test_rig_virtual import (  # noqa: E402
    _FakePlant,
    node_file,
    rig,  # noqa: E402,F401  (the fixture)
    trip_csv_for,
    write_scenario,
)

from btms_hil.diag import bench_ecu, main, read_dtcs, run_fan_test, uds_client  # noqa: E402
from btms_hil.scenario import load_scenario  # noqa: E402
from ecu_ctrl import diagnostics as d  # noqa: E402
from ecu_ctrl.node import EcuNode, build_application  # noqa: E402
from plant_sim.node import build_node  # noqa: E402

DOC = Path(__file__).resolve().parents[1] / "docs" / "diagnostics.md"
# ISO 14229-1 annex D.2 bit positions, written out from the standard (not imported)
TF, TFTOC, PDTC, CDTC, TNCSLC, TFSLC, TNCTOC = (1 << i for i in range(7))


def test_status_bits_follow_iso14229_annex_d():
    mem = d.FaultMemory()
    name = "over_temperature"
    assert mem.status(name) == TNCSLC | TNCTOC                      # after clear / first power-on
    mem.report(name, False, 1.0)
    assert mem.status(name) == 0                                    # tested, passed: nothing set
    mem.report(name, True, 2.0)
    assert mem.status(name) == TF | TFTOC | PDTC | CDTC | TFSLC
    mem.report(name, False, 3.0)                                    # healed: testFailed only clears
    assert mem.status(name) == TFTOC | PDTC | CDTC | TFSLC
    mem.new_operation_cycle()                                       # power cycle: this-cycle bits
    assert mem.status(name) == PDTC | CDTC | TFSLC | TNCTOC
    mem.report(name, False, 1.0)
    mem.new_operation_cycle()                                       # a cycle passed: pending clears
    assert mem.status(name) == CDTC | TFSLC | TNCTOC
    rec = mem.records[name]
    assert (rec.occurrences, rec.first_failed_plant_s, rec.last_failed_plant_s) == (1, 2.0, 2.0)
    assert mem.clear(d.DTC_BY_NAME[name].code) and mem.status(name) == TNCSLC | TNCTOC
    assert not mem.clear(0x123456)                                  # not a DTC of this ECU


def _report(t, **kw):
    base = dict(plant_time_s=t, degraded="", module_temp_c=30.0, inlet_temp_c=25.0, fallback=False,
                timeout_episodes={"PLANT_MEASUREMENTS": 0}, timeouts_active={"PLANT_MEASUREMENTS": False},
                e2e_errors={"PLANT_MEASUREMENTS": 0}, conflicts={"PLANT_MEASUREMENTS": 0})
    return d.SampleReport(**{**base, **kw})


def test_monitors_fail_and_heal_per_sample():
    mem = d.FaultMemory()
    mon = d.DiagnosticMonitor(mem)
    mon.on_sample(_report(0.0))
    mon.on_sample(_report(1.0, module_temp_c=31.5))                 # 1.5 K/s: plausible
    assert mem.matching(TF) == []
    mon.on_sample(_report(2.0, module_temp_c=41.0))                 # +9.5 K in 1 s and above 40 C
    assert {x.name for x, _ in mem.matching(TF)} == {"implausible_module_temp", "over_temperature"}
    mon.on_sample(_report(3.0, module_temp_c=40.5, e2e_errors={"PLANT_MEASUREMENTS": 4},
                          timeout_episodes={"PLANT_MEASUREMENTS": 1}, fallback=True))
    assert {x.name for x, _ in mem.matching(TF)} == {"over_temperature", "e2e_PLANT_MEASUREMENTS",
                                                      "timeout_PLANT_MEASUREMENTS", "solver_fallback"}
    mon.on_sample(_report(4.0, module_temp_c=39.9, e2e_errors={"PLANT_MEASUREMENTS": 4},
                          timeout_episodes={"PLANT_MEASUREMENTS": 1}))  # no new rejects nor episodes
    assert mem.matching(TF) == []
    assert len(mem.matching(CDTC)) == 5                             # confirmed stays until cleared
    # a degraded sample does not complete the sensor tests (no measurement to judge)
    mon.on_sample(_report(5.0, degraded="PLANT_MEASUREMENTS timeout", module_temp_c=float("nan")))
    assert mem.status("over_temperature") & TF == 0


# ------------------------------------------------------------------ UDS over ISO-TP


@pytest.fixture
def bench():
    mem = d.FaultMemory()
    mem.report("timeout_PLANT_MEASUREMENTS", True, 12.5)
    mem.report("over_temperature", False, 12.5)
    with bench_ecu(mem.image()) as bus, uds_client(bus, timeout_s=budget(1.0)) as client:
        yield client


def test_read_count_and_clear_dtcs_with_udsoncan(bench):
    client = bench
    assert client.get_number_of_dtc_by_status_mask(CDTC).service_data.dtc_count == 1
    dtcs = read_dtcs(client, CDTC)
    assert [(x["code"], x["dtc"], x["name"]) for x in dtcs] == [("0xD11087", "U1110-87", "timeout_PLANT_MEASUREMENTS")]
    assert dtcs[0]["status"] == TF | TFTOC | PDTC | CDTC | TFSLC
    # not completed since clear: every DTC but the two tested ones
    n_all = len(d.DTCS)
    assert client.get_number_of_dtc_by_status_mask(TNCSLC).service_data.dtc_count == n_all - 2
    assert len(client.get_supported_dtc().service_data.dtcs) == n_all
    client.clear_dtc(0xFFFFFF)
    assert client.get_number_of_dtc_by_status_mask(CDTC).service_data.dtc_count == 0
    assert client.get_number_of_dtc_by_status_mask(TNCSLC).service_data.dtc_count == n_all


def test_dids_sessions_and_security(bench):
    client = bench
    vals = client.read_data_by_identifier([d.DID_SOFTWARE_VERSION, d.DID_ACTIVE_SESSION]).service_data.values
    assert vals[d.DID_SOFTWARE_VERSION].startswith("btms-hil") and vals[d.DID_ACTIVE_SESSION] == (1,)
    client.conn.send(b"\x22\x12\x34")                              # unknown DID: requestOutOfRange
    assert client.conn.wait_frame(timeout=budget(1.0)) == b"\x7f\x22\x31"
    with pytest.raises(ue.NegativeResponseException) as exc:      # the fan test needs extended + unlock
        client.start_routine(d.RID_FAN_TEST)
    assert exc.value.response.code == 0x7F
    client.change_session(d.SESSION_EXTENDED)
    with pytest.raises(ue.NegativeResponseException) as exc:
        client.start_routine(d.RID_FAN_TEST)
    assert exc.value.response.code == 0x33                          # securityAccessDenied
    seed = client.request_seed(1).service_data.seed
    with pytest.raises(ue.NegativeResponseException) as exc:
        client.send_key(1, (d.security_key(int.from_bytes(seed, "big")) ^ 1).to_bytes(4, "big"))
    assert exc.value.response.code == 0x35                          # invalidKey
    client.unlock_security_access(1)                                # the documented algorithm
    assert client.read_data_by_identifier(d.DID_ACTIVE_SESSION).service_data.values[d.DID_ACTIVE_SESSION] == (3,)
    client.change_session(d.SESSION_DEFAULT)                        # a session change relocks
    client.change_session(d.SESSION_EXTENDED)
    with pytest.raises(ue.NegativeResponseException) as exc:
        client.start_routine(d.RID_FAN_TEST)
    assert exc.value.response.code == 0x33


def test_a_client_from_the_documented_table_alone(bench):
    """Raw ISO 14229 bytes built only from docs/diagnostics.md's tables (no project import)."""
    text = DOC.read_text()
    ids = dict(re.findall(r"\| (UDS_ECU_REQUEST|UDS_ECU_RESPONSE) \| 0x([0-9A-F]{3}) \|", text))
    assert ids == {"UDS_ECU_REQUEST": "7E0", "UDS_ECU_RESPONSE": "7E8"}
    dtcs = {int(code, 16): name for code, name in re.findall(r"^\| 0x([0-9A-F]{6}) \| [PCBU]\w{4}-\w\w \| `(\w+)` \|",
                                                           text, re.M)}
    assert {x.code: x.name for x in d.DTCS} == dtcs                 # the table is the code's, complete
    dids = {int(did, 16): fmt for did, fmt in re.findall(r"^\| 0x([0-9A-F]{4}) \| [^|]+ \| `([^`]+)` \|", text, re.M)}
    client = bench
    conn = client.conn
    conn.send(bytes((0x19, 0x02, CDTC)))
    resp = conn.wait_frame(timeout=budget(1.0))
    assert resp[:2] == b"\x59\x02"
    records = [(int.from_bytes(resp[i:i + 3], "big"), resp[i + 3]) for i in range(3, len(resp), 4)]
    assert [(dtcs[c], s & CDTC) for c, s in records] == [("timeout_PLANT_MEASUREMENTS", CDTC)]
    for did in (0x0100, 0x0101, 0x0102):
        conn.send(bytes((0x22,)) + did.to_bytes(2, "big"))
        resp = conn.wait_frame(timeout=budget(1.0))
        assert resp[:3] == b"\x62" + did.to_bytes(2, "big") and len(resp) - 3 == struct.calcsize(dids[did])


def doc_tables() -> tuple[tuple[int, int], dict[int, str]]:
    """((request ID, response ID), {DTC code: name}) read from docs/diagnostics.md alone."""
    text = DOC.read_text()
    ids = dict(re.findall(r"\| (UDS_ECU_REQUEST|UDS_ECU_RESPONSE) \| 0x([0-9A-F]{3}) \|", text))
    dtcs = {int(code, 16): name for code, name in re.findall(r"^\| 0x([0-9A-F]{6}) \| [PCBU]\w{4}-\w\w \| `(\w+)` \|",
                                                           text, re.M)}
    return (int(ids["UDS_ECU_REQUEST"], 16), int(ids["UDS_ECU_RESPONSE"], 16)), dtcs


def doc_client_dtcs(bus, status_mask: int = CDTC, timeout_s: float = 2.0) -> list[tuple[str, int]]:
    """ReadDTCInformation reportDTCByStatusMask with raw can-isotp (its defaults, the doc's IDs
    and 0xCC padding) and hand-built ISO 14229 bytes: [(DTC name from the doc's table, status)]."""
    import isotp

    (req, res), names = doc_tables()
    stack = isotp.CanStack(bus, address=isotp.Address(isotp.AddressingMode.Normal_11bits, txid=req, rxid=res),
                           params={"tx_padding": 0xCC, "tx_data_min_length": 8})
    stack.start()
    try:
        stack.send(bytes((0x19, 0x02, status_mask)))
        resp = stack.recv(block=True, timeout=timeout_s)
    finally:
        stack.stop()
    assert resp is not None and resp[:2] == b"\x59\x02", resp
    return [(names[int.from_bytes(resp[i:i + 3], "big")], resp[i + 3]) for i in range(3, len(resp), 4)]


def test_a_raw_isotp_client_from_the_documented_table_reads_a_fault_memory():
    """No udsoncan, no project code on the tester's side: can-isotp with the doc's IDs."""
    mem = d.FaultMemory()
    for name in ("timeout_PLANT_MEASUREMENTS", "e2e_PLANT_STATUS", "over_temperature"):
        mem.report(name, True, 3.0)
    mem.report("over_temperature", False, 4.0)                     # healed: confirmed, not failing
    with bench_ecu(mem.image()) as bus:
        confirmed = doc_client_dtcs(bus, CDTC)
        failing = doc_client_dtcs(bus, TF)
    assert {n for n, s in confirmed} == {"timeout_PLANT_MEASUREMENTS", "e2e_PLANT_STATUS", "over_temperature"}
    assert all(s & CDTC for _, s in confirmed)
    assert {n for n, _ in failing} == {"timeout_PLANT_MEASUREMENTS", "e2e_PLANT_STATUS"}


# ------------------------------------------------------------------ the ECU node


def test_live_ecu_records_timeout_and_e2e_dtcs_and_keeps_them_in_its_image(tmp_path, rig):  # noqa: F811
    """Corrupt measurement frames (bad CRC) for 1.3 s of plant time: the ECU's UDS server,
    queried during the run, reports the E2E and timeout DTCs of PLANT_MEASUREMENTS confirmed and
    the temperature the fake plant sends; the image it writes at the end holds the same."""
    # 2x on the idle reference host, slower on a busier one (150 ms wall of timeout at 2x: a loaded
    # host's sleep jitter does not time frames out)
    rtf = scaled_realtime_factor(2.0)
    scn = load_scenario(write_scenario(tmp_path, duration_s=8.0, rtf=rtf))
    ecu = EcuNode(rig.bus(), build_application(node_file(scn, rig), trip_csv_for(scn, tmp_path)),
                  realtime_factor=rtf, out_dir=tmp_path / "ecu")
    th, stop = rig.start(ecu.run)
    assert ecu.ready.wait(budget(10))
    fake = _FakePlant(rig.bus())
    corrupt = set(range(15, 28))
    t0 = time.monotonic()
    for i in range(41):
        fake.period(i / 10, 32.0 + 0.01 * i, corrupt_meas=i in corrupt)
        pace(t0, i + 1, 0.1 / rtf)
    time.sleep(budget(0.05))
    with uds_client(rig.bus(), timeout_s=budget(2.0)) as client:
        confirmed = {x["name"] for x in read_dtcs(client, CDTC)}
        temps = client.read_data_by_identifier(d.DID_TEMPERATURES).service_data.values[d.DID_TEMPERATURES]
        failing = {x["name"] for x in read_dtcs(client, TF)}
    stop.set()
    th.join(budget(10))
    assert confirmed == {"timeout_PLANT_MEASUREMENTS", "e2e_PLANT_MEASUREMENTS"}
    assert failing == set()                                         # healed by the end
    assert temps == pytest.approx((32.4, 25.0), abs=0.006)          # the last sample's (t = 4 s) frame
    image = json.loads((tmp_path / "ecu" / "ecu_dtc.json").read_text())
    assert d.confirmed_dtcs(image) == sorted(confirmed, key=lambda n: d.DTC_BY_NAME[n].code)
    row = next(r for r in image["dtcs"] if r["name"] == "timeout_PLANT_MEASUREMENTS")
    assert row["occurrences"] == 1 and 1.5 < row["first_failed_plant_s"] < 3.0


def test_fan_test_routine_is_applied_by_the_real_plant(tmp_path, rig):  # noqa: F811
    """RoutineControl 0x0201 (extended session, unlocked) commands 60 m/s for 3 samples: the
    plant node applies it (PLANT_STATUS.FanVelocityApplied on the bus) and the routine's result
    reports what the plant applied; then the controller commands again."""
    scn = load_scenario(write_scenario(tmp_path, duration_s=30.0, initial_temp_c=30.0))
    f = node_file(scn, rig)
    ecu = EcuNode(rig.bus(), build_application(f, trip_csv_for(scn, tmp_path)), realtime_factor=scn.rig.realtime_factor,
                  out_dir=tmp_path / "ecu")
    plant = build_node(f, rig.bus(), out_dir=tmp_path / "plant")
    rig.start(ecu.run)
    assert ecu.ready.wait(budget(10))
    rig.start(plant.run)
    rtf = scn.rig.realtime_factor
    time.sleep(5.0 / rtf)                                           # ~5 s plant time of normal control
    assert not [m for m in rig.tap.frames if m.arbitration_id >= 0x7E0]   # neither node sends UDS/XCP unasked
    with uds_client(rig.bus(), timeout_s=budget(2.0)) as client:
        res = run_fan_test(client, 60.0, 3, wait_s=budget(10.0))
    time.sleep(3.0 / rtf)                                           # the controller's samples after it
    cmds = [(int(v["ControlStep"]), v["FanVelocityCmd"]) for _, v in rig.tap.decoded("ECU_FAN_COMMAND")]
    tested = [k for k, fan in cmds if fan == pytest.approx(60.0)]
    assert len(tested) == 3 and tested == list(range(tested[0], tested[0] + 3))
    assert all(fan < 60.0 for k, fan in cmds if k > tested[-1])    # 30 C: the thermostat's command again
    applied = [v["FanVelocityApplied"] for _, v in rig.tap.decoded("PLANT_STATUS")]
    assert max(applied) == pytest.approx(60.0)
    assert res == {"state": "completed", "samples": 3, "applied_max_mps": pytest.approx(60.0)}
    events = [r for r in ecu.events.rows if r["source"] == "UDS"]
    assert events and "fan test started: 60.00 m/s" in events[0]["detail"]


def test_btms_diag_reads_a_run_folders_fault_memory(tmp_path, capsys):
    mem = d.FaultMemory()
    mem.report("timeout_PLANT_MEASUREMENTS", True, 3.0)
    (tmp_path / "ecu_dtc.json").write_text(json.dumps(mem.image()))
    assert main(["--nvm", str(tmp_path), "--dtc", "--count", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["count"] == 1 and [x["dtc"] for x in out["dtcs"]] == ["U1110-87"]
    assert main(["--nvm", str(tmp_path / "missing"), "--dtc"]) == 2
    assert main(["--nvm", str(tmp_path), "--mask", "0x100", "--dtc"]) == 2
    assert "allowed" in capsys.readouterr().err


def test_unknown_request_ids_never_reach_the_e2e_monitor(tmp_path, rig):  # noqa: F811
    """A UDS request is routed to the diagnostic shell, not counted as an unknown or rejected
    plant frame (MeasRejectCount stays 0)."""
    scn = load_scenario(write_scenario(tmp_path, duration_s=8.0))
    ecu = EcuNode(rig.bus(), build_application(node_file(scn, rig), trip_csv_for(scn, tmp_path)),
                  realtime_factor=scn.rig.realtime_factor)
    th, stop = rig.start(ecu.run)
    assert ecu.ready.wait(budget(10))
    tester = rig.bus()
    tester.send(can.Message(arbitration_id=0x7E0, data=bytes((0x02, 0x10, 0x03)) + b"\xcc" * 5, is_extended_id=False))
    deadline = time.monotonic() + budget(2.0)
    while time.monotonic() < deadline and not any(m.arbitration_id == 0x7E8 for m in rig.tap.frames):
        time.sleep(0.01)
    stop.set()
    th.join(budget(10))
    resp = next(m for m in rig.tap.frames if m.arbitration_id == 0x7E8)
    assert bytes(resp.data[:3]) == b"\x06\x50\x03" and len(resp.data) == 8
    assert ecu.monitor.reject_total() == 0 and ecu.monitor.unknown_id_count == 0


def test_a_contract_without_the_transport_frames_runs_the_ecu_without_diagnostics(tmp_path):
    """A DBC without the UDS/XCP frames (a foreign contract) loads strict and the ECU node runs
    without a diagnostic shell: nothing of it is required by the loop."""
    import cantools

    from dbc.codec import DEFAULT_DBC_PATH

    ids = ("2016", "2024", "2032", "2033")
    lines = [ln for ln in DEFAULT_DBC_PATH.read_text().splitlines(keepends=True)
             if not (ln.startswith(("CM_ BO_ ", "CM_ SG_ ")) and ln.split()[2] in ids)
             and not (ln.startswith('BA_ "TransportProtocol" BO_ ') and ln.split()[3] in ids)]
    text = re.sub(r"BO_ (2016|2024|2032|2033) .*?\n\n", "", "".join(lines), flags=re.S)
    path = tmp_path / "foreign.dbc"
    path.write_text(text)
    db = cantools.database.load_file(str(path), strict=True)
    assert not [m for m in db.messages if m.frame_id >= 0x7E0]
    scn = load_scenario(write_scenario(tmp_path, duration_s=8.0))
    ecu = EcuNode(can.Bus(interface="virtual", channel=f"foreign-{id(db)}"),
                  build_application(scn.file, trip_csv_for(scn, tmp_path)), db=str(path),
                  realtime_factor=scn.rig.realtime_factor)
    assert ecu.diag is None and ecu._receiver.transport_ids == frozenset()
    ecu.bus.shutdown()
