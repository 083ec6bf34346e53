"""can-utils against the running rig on a real SocketCAN vcan0 (issue 5).

Tools we did not write talk to our bus: ``candump -L`` records, ``cansend`` injects
hand-built ECU_FAN_COMMAND frames, ``cangen`` floods random frames.  Plant and ECU run as
two OS processes (``python -m plant_sim.node`` / ``python -m ecu_ctrl.node``), the way the
rig runs.  A python start costs ~10-20 s in the 1-vCPU qemu guest, so the module starts each
node ONCE and scripts one run through its phases; the tests then judge the evidence, mostly
the candump log (the third-party client's view) and the plant's own records:

    ECU up, plant up -> clean run (to plant time CLEAN_END_S)      test 1: log decodes, cycles
    -> cansend: wrong CRC, then a replay of a genuine command      test 2: rejected / a repeat, fan kept
    -> cangen: random IDs/DLCs/data, then random data on 0x100      test 2: no crash, none accepted
    -> kill -9 of the ECU in mid command cycle                      test 3: safe fan in < 3 cycles
    -> SIGINT plant, stop candump

The scenario (tests/data/vcan_canutils.yaml) runs in real time (1.0x) with a 0.1 s plant step,
which the guest keeps (overruns are reported).  The rule-based ECU commands 12 m/s (the
module starts above its 35 degC threshold), the plant's safe fan is 30 m/s and every
injected command asks for 77.77 m/s, so the three can never be confused.

Run: launch_scripts/vm/pytest-vcan tests/test_vcan_canutils.py -q   (or on a host with vcan0).
BTMS_KEEP_RUN=DIR copies the run folder (bus.log, plant.csv, node logs, summaries) to DIR.
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np
import pytest
import yaml
from _shared import budget, realtime_factor_now

from btms_hil.scenario import load_scenario
from dbc import MessageMonitor, check_log, e2e_crc, load_database
from dbc.bus import BusUnavailable, open_bus

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "tests" / "data" / "vcan_canutils.yaml"
DB = load_database()
CMD, STATUS, DIAG = (DB.get_message_by_name(n) for n in ("ECU_FAN_COMMAND", "PLANT_STATUS", "PLANT_DIAG"))
INJECTED_FAN_MPS = 77.77          # no ECU command, no safe value: any trace of it is an accepted fake
CLEAN_END_S = 10.0                # plant time of the clean phase (10 commands, 100 PLANT_STATUS)
CYCLE_TOLERANCE = 0.05            # median cycle vs DBC cycle / real-time factor, relative
# budgets in seconds of the idle reference host, scaled by this machine's speed now (tests/_shared.py:
# the idle guest is ~20x slower, so 12 s -> ~240 s there, and more on a busy host)
START_TIMEOUT_S = budget(12.0)    # a node's python start (~10-20 s measured in the idle guest)
MARGIN_S = budget(0.5)            # slack on a wait that is otherwise plant time (~10 s in the idle guest)
CANGEN_GAP_MS, CANGEN_FRAMES = 10, 150     # 100 frames/s: each costs the guest's nodes ~5 ms of python


# ----------------------------------------------------------------------------- helpers

class Tap(can.Listener):
    """The test's own live view (commands, status, diag only; kernel-filtered): just enough to
    sequence the phases.  Every assertion is made on the candump log instead."""

    def __init__(self):
        self.frames: list[can.Message] = []
        self.lock = threading.Lock()

    def on_message_received(self, msg):
        with self.lock:
            self.frames.append(msg)

    def genuine(self, message, since: float = 0.0) -> list[tuple[float, dict, can.Message]]:
        """CRC-valid frames of one message since a time (enough to tell ours from cangen's)."""
        with self.lock:
            frames = [m for m in self.frames if m.arbitration_id == message.frame_id and m.timestamp > since]
        return [(m.timestamp, message.decode(m.data, decode_choices=False), m) for m in frames
                if len(m.data) == 8 and m.data[7] == e2e_crc(m.arbitration_id, m.data)]


def command_payload(counter: int, control_step: int, *, crc_ok: bool) -> bytes:
    """An ECU_FAN_COMMAND asking for INJECTED_FAN_MPS, CRC right or deliberately wrong."""
    data = bytearray(CMD.encode({"FanVelocityCmd": INJECTED_FAN_MPS, "TemperingPowerCmd": 0.0,
                                 "ControllerMode": 1, "ControlStep": control_step,
                                 "ECU_FAN_COMMAND_Counter": counter, "ECU_FAN_COMMAND_CRC": 0}))
    crc = e2e_crc(CMD.frame_id, data)
    data[7] = crc if crc_ok else crc ^ 0x5A
    return bytes(data)


CANGEN_LINE = re.compile(r"^\s*\S+\s+([0-9A-Fa-f]{3})#([0-9A-Fa-f.]*)\s*$")


def parse_cangen(stdout: str) -> list[tuple[int, bytes]]:
    """Frames cangen -v says it sent (``  vcan0  1F7#9F.27.E7``)."""
    out = []
    for line in stdout.splitlines():
        m = CANGEN_LINE.match(line)
        assert m, f"unexpected cangen -v line {line!r}"
        out.append((int(m.group(1), 16), bytes.fromhex(m.group(2).replace(".", ""))))
    return out


def tail(path: Path, n: int = 15) -> str:
    return "\n".join(path.read_text(errors="replace").splitlines()[-n:]) if path.exists() else "(no log)"


@dataclass
class RigRun:
    """Evidence of the scripted run (wall times are time.time(), the bus timestamps' clock)."""

    out: Path
    rtf: float
    cmd_cycle_s: float            # plant seconds
    step_s: float
    safe_fan_mps: float
    marks: dict = field(default_factory=dict)
    injected: list = field(default_factory=list)        # (wall time, id, data, what)
    cangen: list = field(default_factory=list)          # (id, data) as cangen -v printed them
    alive_after_cangen: dict = field(default_factory=dict)
    rc: dict = field(default_factory=dict)
    log: list = field(default_factory=list)             # can.Message from candump's log
    plant_summary: dict = field(default_factory=dict)

    def frames(self, message, t0: float = -math.inf, t1: float = math.inf) -> list[can.Message]:
        return [m for m in self.log if m.arbitration_id == message.frame_id and t0 <= m.timestamp < t1]

    def statuses(self, t0: float = -math.inf, t1: float = math.inf) -> list[tuple[float, dict]]:
        """The plant's PLANT_STATUS frames from the log (not cangen's: those are known byte for byte)."""
        foreign = {d for i, d in self.cangen if i == STATUS.frame_id}
        return [(m.timestamp, STATUS.decode(m.data, decode_choices=False)) for m in self.frames(STATUS, t0, t1)
                if bytes(m.data) not in foreign]

    def plant_time(self, wall: float) -> float:
        """Plant time at a wall instant, interpolated on the PLANT_STATUS stream."""
        st = self.statuses()
        return float(np.interp(wall, [t for t, _ in st], [v["PlantTime"] for _, v in st]))


class Processes:
    """Our child processes, stopped by pid on the way out (never by name)."""

    def __init__(self):
        self.procs: dict[str, subprocess.Popen] = {}
        self.files: list = []

    def start(self, name: str, cmd: list[str], log: Path, stdout: Path | None = None) -> subprocess.Popen:
        err = log.open("w")
        out = stdout.open("w") if stdout else err
        self.files += [err, out]
        self.procs[name] = subprocess.Popen(cmd, cwd=str(ROOT), stdin=subprocess.DEVNULL, stdout=out, stderr=err)
        return self.procs[name]

    def stop(self, name: str, timeout_s: float = 60.0) -> int | None:
        proc = self.procs.get(name)
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return proc.returncode

    def stop_all(self) -> None:
        for name in list(self.procs):
            self.stop(name, 10.0)
        for fh in self.files:
            fh.close()


def wait_for(cond, timeout_s: float, what: str, procs: Processes, out: Path, must_live=("plant", "ecu")):
    end = time.time() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        for name in must_live:
            p = procs.procs.get(name)
            if p is not None and p.poll() is not None:
                pytest.fail(f"{name} exited ({p.returncode}) while waiting for {what}:\n{tail(out / (name + '.log'))}")
        if time.time() > end:
            pytest.fail(f"timed out after {timeout_s:.0f} s waiting for {what}\nplant:\n{tail(out / 'plant.log')}"
                        f"\necu:\n{tail(out / 'ecu.log')}")
        time.sleep(0.01)


def cansend(frame_id: int, data: bytes, channel: str) -> float:
    t = time.time()
    subprocess.run(["cansend", channel, f"{frame_id:03X}#{data.hex().upper()}"], check=True, timeout=budget(30))
    return t


# ----------------------------------------------------------------------------- the run

@pytest.fixture(scope="module")
def run(tmp_path_factory) -> RigRun:
    # real time in the idle guest, slower when it measures slower (the bounds are in plant time)
    data = yaml.safe_load(SCENARIO.read_text())
    data["rig"]["realtime_factor"] = realtime_factor_now()
    path = tmp_path_factory.mktemp("scenario") / SCENARIO.name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    scn = load_scenario(path)
    assert scn.rig.interface == "socketcan"
    channel, rtf = scn.rig.channel, scn.rig.realtime_factor
    r = RigRun(out=tmp_path_factory.mktemp("canutils"), rtf=rtf,
               cmd_cycle_s=float(scn.controller.get("sample_s", CMD.cycle_time / 1000.0)),
               step_s=scn.plant.step_s, safe_fan_mps=scn.plant.safe_fan_mps)
    out, cmd_wall = r.out, r.cmd_cycle_s / rtf
    try:
        tap_bus = open_bus(scn.rig, can_filters=[{"can_id": m.frame_id, "can_mask": 0x7FF}
                                                  for m in (CMD, STATUS, DIAG)])
    except BusUnavailable as exc:
        pytest.fail(f"{exc}\n(run: launch_scripts/vm/pytest-vcan tests/test_vcan_canutils.py)", pytrace=False)
    tap = Tap()
    notifier = can.Notifier(tap_bus, [tap], timeout=0.05)
    procs = Processes()
    py = sys.executable
    try:
        procs.start("candump", ["candump", "-L", channel], out / "candump.err", stdout=out / "bus.log")
        procs.start("ecu", [py, "-m", "ecu_ctrl.node", str(path), "--out", str(out)], out / "ecu.log")
        t0 = time.time()
        wait_for(lambda: (out / "ecu.ready").exists(), START_TIMEOUT_S, "the ECU's ecu.ready", procs, out, ("ecu",))
        r.marks["ecu_start_s"] = time.time() - t0
        t0 = time.time()
        procs.start("plant", [py, "-m", "plant_sim.node", str(path), "--out", str(out)], out / "plant.log")
        wait_for(lambda: tap.genuine(STATUS), START_TIMEOUT_S, "the plant's first PLANT_STATUS", procs, out)
        r.marks["plant_start_s"] = time.time() - t0

        # -- clean phase
        wait_for(lambda: any(v["PlantTime"] >= CLEAN_END_S for _, v, _ in tap.genuine(STATUS)),
                 CLEAN_END_S / rtf * 4 + 3 * MARGIN_S, f"plant time {CLEAN_END_S} s", procs, out)
        r.marks["clean_end"] = time.time()

        # -- cansend: a command with a wrong CRC (next counter, so only the CRC is wrong)
        _, last, _ = tap.genuine(CMD)[-1]
        data = command_payload((last["ECU_FAN_COMMAND_Counter"] + 1) % 16, last["ControlStep"] + 1, crc_ok=False)
        r.injected.append((cansend(CMD.frame_id, data, channel), CMD.frame_id, data, "crc"))
        t_crc = r.injected[-1][0]
        wait_for(lambda: len(tap.genuine(DIAG, t_crc)) >= 2, 10 * DIAG.cycle_time / 1000 / rtf + MARGIN_S,
                 "two PLANT_DIAG after the wrong-CRC frame", procs, out)

        # -- cansend: right after a genuine command, a byte-exact replay of it: the E2E rules make
        # it a repeat (no new data, not an error; the same counter with OTHER data would be a
        # sequence conflict and put the plant in its safe state, tested on the host)
        now = time.time()
        wait_for(lambda: tap.genuine(CMD, now), 4 * cmd_wall + MARGIN_S, "a fresh ECU command", procs, out)
        data = bytes(tap.genuine(CMD, now)[0][2].data)
        r.injected.append((cansend(CMD.frame_id, data, channel), CMD.frame_id, data, None))
        t_stall = r.injected[-1][0]
        r.marks["stall_lead_s"] = t_stall - tap.genuine(CMD, now)[0][0]
        wait_for(lambda: len(tap.genuine(DIAG, t_stall)) >= 2, 10 * DIAG.cycle_time / 1000 / rtf + MARGIN_S,
                 "two PLANT_DIAG after the replayed frame", procs, out)

        # -- cangen: random IDs, DLCs and data; then random data on the command ID
        r.marks["cangen_start"] = time.time()
        for args in (["-I", "r", "-L", "r", "-D", "r"], ["-I", f"{CMD.frame_id:03X}", "-L", "8", "-D", "r"]):
            gap_ms = f"{CANGEN_GAP_MS / rtf:.0f}"      # the same random frames per plant second
            gen = subprocess.run(["cangen", channel, *args, "-g", gap_ms, "-n", str(CANGEN_FRAMES), "-v"],
                                 capture_output=True, text=True, timeout=budget(120))
            assert gen.returncode == 0, gen.stderr
            r.cangen += parse_cangen(gen.stdout)
        r.marks["cangen_end"] = time.time()
        t_after = time.time() + 4 * cmd_wall           # 4 command cycles later: still running, still ECU's
        wait_for(lambda: time.time() > t_after and tap.genuine(CMD, t_after), 4 * cmd_wall + 2 * MARGIN_S,
                 "ECU commands after cangen", procs, out)
        r.alive_after_cangen = {n: procs.procs[n].poll() is None for n in ("plant", "ecu")}

        # -- kill -9 of the ECU half a command cycle after one of its commands
        now = time.time()
        wait_for(lambda: tap.genuine(CMD, now), 4 * cmd_wall + MARGIN_S, "a command before the kill", procs, out)
        t_cmd = tap.genuine(CMD, now)[0][0]
        time.sleep(max(t_cmd + 0.5 * cmd_wall - time.time(), 0.0))
        r.marks["kill"] = time.time()
        os.kill(procs.procs["ecu"].pid, signal.SIGKILL)
        t_kill = r.marks["kill"]
        wait_for(lambda: any(v["SafeFanActive"] for _, v, _ in tap.genuine(STATUS, t_kill)), 10 * cmd_wall + MARGIN_S,
                 "SafeFanActive after the kill", procs, out, ("plant",))
        t_more = time.time() + cmd_wall                 # one more command cycle on the safe fan
        wait_for(lambda: time.time() > t_more, 2 * cmd_wall + MARGIN_S / 2, "the end of the run", procs, out,
                 ("plant",))
    finally:
        r.rc = {name: procs.stop(name) for name in ("plant", "ecu", "candump")}
        procs.stop_all()
        notifier.stop()
        tap_bus.shutdown()
        if os.environ.get("BTMS_KEEP_RUN"):            # e.g. a folder in the project, to read after a VM run
            shutil.copytree(out, os.environ["BTMS_KEEP_RUN"], dirs_exist_ok=True)
    r.rc["ecu"] = procs.procs["ecu"].returncode
    assert r.rc["plant"] == 0, f"plant exit {r.rc['plant']}:\n{tail(out / 'plant.log')}"
    r.log = list(can.LogReader(str(out / "bus.log")))
    r.plant_summary = json.loads((out / "plant_summary.json").read_text())
    ps = r.plant_summary
    print(f"[canutils] ECU start {r.marks['ecu_start_s']:.1f} s, plant start {r.marks['plant_start_s']:.1f} s; "
          f"plant {ps['steps']} steps at {rtf:g}x: overruns {ps['overruns']}, lateness p50/p99/max "
          f"{ps['lateness_p50_ms']:.2f}/{ps['lateness_p99_ms']:.2f}/{ps['lateness_max_ms']:.2f} ms; "
          f"{len(r.log)} frames logged by candump")
    marks = [("clean_end", "clean run"), ("cangen_start", "cansend"), ("cangen_end", "cangen"), ("kill", "settle"),
             (math.inf, "kill")]
    foreign = {d for i, d in r.cangen if i == DIAG.frame_id}
    diag = [(m.timestamp, DIAG.decode(m.data)) for m in r.frames(DIAG) if bytes(m.data) not in foreign]
    total, parts = 0, []
    for key, label in marks:
        upto = r.marks.get(key, key) if isinstance(key, str) else key
        seen = [d["PlantOverruns"] for t, d in diag if t < upto]
        parts.append(f"{label} {seen[-1] - total if seen else 0}")
        total = seen[-1] if seen else total
    print("[canutils] plant overruns by phase (PLANT_DIAG): " + ", ".join(parts))
    return r


def replay(r: RigRun) -> tuple[MessageMonitor, list]:
    """The contract's verdict on the exact stream the plant received: candump saw the same frames
    in the same order on vcan0 (the plant's own frames are not ECU messages: unknown to it).
    Returns the monitor after the whole log and, per log frame, (accepted values or None,
    reject reason or None)."""
    if getattr(r, "_replay", None) is None:
        mon = MessageMonitor("PLANT", realtime_factor=r.rtf,
                             cycle_times_s={n: r.cmd_cycle_s for n in ("ECU_FAN_COMMAND", "ECU_STATUS", "ECU_DIAG")})
        verdicts = []
        for m in r.log:
            before = mon.reject_total() + mon.unknown_id_count
            values = mon.update_from_message(m)
            rejected = mon.reject_total() + mon.unknown_id_count > before
            verdicts.append((values, mon.last_reject[1] if rejected else None))
        r._replay = (mon, verdicts)
    return r._replay


def log_index(r: RigRun, t: float, ident: int, data: bytes) -> int:
    """Index in candump's log of the frame sent at wall time t (the kernel stamps it later)."""
    return next(i for i, m in enumerate(r.log)
                if m.timestamp >= t and m.arbitration_id == ident and bytes(m.data) == data)


# ----------------------------------------------------------------------------- test 1

def test_candump_log_of_the_clean_run_decodes_with_valid_counters_crcs_and_cycles(run):
    """candump -L's record of the clean run (the plant's first frame to plant time CLEAN_END_S):
    every frame of every E2E message of the DBC is known, has a valid CRC and a counter +1 mod 16
    (dbc.check_log: cantools decoding), the median cycle of each message is its DBC
    GenMsgCycleTime / real-time factor within 5 %, and no gap reaches 3 cycles (no receiver
    timed anything out).  No frame was lost by the third-party client: its count per plant
    message equals what the plant says it sent (plus what cansend/cangen added on that ID)."""
    r = run
    plant_ids = {DB.get_message_by_name(n).frame_id for n in r.plant_summary["frames_sent"]}
    t_start = next(m.timestamp for m in r.log if m.arbitration_id in plant_ids)
    clean = [m for m in r.log if t_start <= m.timestamp < r.marks["clean_end"]]
    clean_log = r.out / "clean.log"
    clean_log.write_text("".join(f"({m.timestamp:.6f}) {m.channel or 'vcan0'} {m.arbitration_id:03X}#"
                                 f"{bytes(m.data).hex().upper()}\n" for m in clean))
    report = check_log(clean_log, realtime_factor=r.rtf, cycle_tolerance=CYCLE_TOLERANCE,
                       cycle_times_s={n: r.cmd_cycle_s for n in ("ECU_FAN_COMMAND", "ECU_STATUS", "ECU_DIAG")})
    diag = [DIAG.decode(m.data) for m in clean if m.arbitration_id == DIAG.frame_id]
    print(report.summary())
    print(f"[canutils] clean run: plant overruns {diag[-1]['PlantOverruns']} by plant time {CLEAN_END_S:g} s, "
          f"largest step lateness per DIAG cycle {max(d['StepJitterMax'] for d in diag):.2f} ms")
    assert report.ok, report.summary()
    for name, m in report.messages.items():
        if name == "ECU_FAN_COMMAND_MAC":         # the optional SecOC profile: off in this run
            assert m.frames == 0
            continue
        assert m.frames >= CLEAN_END_S * 1000 / DB.get_message_by_name(name).cycle_time - 1, (name, m)
        assert m.accepted == m.frames, (name, m)
        assert m.cycle_max_s < 3 * m.expected_cycle_s, f"{name}: a gap of {m.cycle_max_s * 1e3:.1f} ms"
    # the plant loop kept its clock: PlantTime steps by exactly one 100 ms cycle per status frame
    st = [v["PlantTime"] for _, v in r.statuses(t1=r.marks["clean_end"])]
    assert np.allclose(np.diff(st), STATUS.cycle_time / 1000.0, atol=1e-6)
    # no loss in the whole run: candump's count per plant message = plant's count + injected frames
    injected: dict[int, int] = {}
    for ident, _ in r.cangen + [(i, d) for _, i, d, _ in r.injected]:
        injected[ident] = injected.get(ident, 0) + 1
    for name, sent in r.plant_summary["frames_sent"].items():
        ident = DB.get_message_by_name(name).frame_id
        assert len(r.frames(DB.get_message_by_name(name))) == sent + injected.get(ident, 0), name


# ----------------------------------------------------------------------------- test 2

def test_cansend_wrong_crc_rejected_and_a_replay_is_a_repeat_and_change_nothing(run):
    """The hand-built ECU_FAN_COMMAND with a wrong CRC (77.77 m/s) raises PLANT_DIAG.CmdRejectCount
    by one (read from candump's log); the byte-exact replay of a genuine command is a repeat, not
    a reject (the contract's verdict on both in their place in the stream); 77.77 m/s never
    reaches the plant's applied fan: PLANT_STATUS keeps the ECU's command, plant.csv never holds it."""
    r = run
    (t_crc, _, _, _), (t_stall, _, _, _) = r.injected
    def diag_counts(t0, t1):
        return [DIAG.decode(m.data)["CmdRejectCount"] for m in r.frames(DIAG, t0, t1)]
    assert set(diag_counts(-math.inf, t_crc)) == {0}, "commands rejected before any injection"
    after_crc = diag_counts(t_crc, t_stall)
    assert after_crc[-1] == 1 and set(after_crc) <= {0, 1}, after_crc
    after_stall = diag_counts(t_stall, r.marks["cangen_start"])
    # the contract's verdict on each injected frame in its place in the bus stream
    _, verdicts = replay(r)
    for (t, ident, data, reason) in r.injected:
        assert verdicts[log_index(r, t, ident, data)] == (None, reason), reason
    expected = sum(v[1] is not None for m, v in zip(r.log, verdicts)
                   if m.arbitration_id == CMD.frame_id and m.timestamp < r.marks["cangen_start"])
    assert after_stall[-1] == expected, (after_stall, expected)
    print(f"[canutils] CmdRejectCount on the bus: before {diag_counts(-math.inf, t_crc)[-1]}, after the wrong CRC "
          f"{after_crc[-1]}, after the replay {after_stall[-1]} (sent {r.marks['stall_lead_s'] * 1e3:.0f} ms "
          f"after the genuine command)")
    assert expected == 1, f"{expected} rejects: only the wrong CRC is one (a replay is a repeat)"
    # the applied fan is the ECU's command throughout the injections
    ecu_fans = {round(CMD.decode(m.data)["FanVelocityCmd"], 2) for m in r.frames(CMD, -math.inf, t_crc)}
    window = r.statuses(t_crc, r.marks["cangen_start"])
    assert window and all(v["SafeFanActive"] == 0 for _, v in window)
    assert {round(v["FanVelocityApplied"], 2) for _, v in window} <= ecu_fans, ecu_fans
    rows = np.genfromtxt(r.out / "plant.csv", delimiter=",", names=True)
    for col in ("fan_velocity_mps", "cmd_fan_velocity_mps"):
        assert not np.any(np.isclose(rows[col], INJECTED_FAN_MPS, atol=0.006)), col


def test_cangen_random_traffic_no_crash_and_no_random_command_accepted(run):
    """2 x 150 cangen frames (random ID/DLC/data, then random data on 0x100) against the running
    nodes: both processes survive and the ECU's commands keep being applied; the plant accepted
    and rejected exactly the command frames the contract's rule accepts and rejects in the logged
    stream (its counts by reason equal a replay of candump's log), and the applied fan only ever
    took values of accepted commands or, before the first command, the safe fan."""
    r = run
    assert r.alive_after_cangen == {"plant": True, "ecu": True}
    assert len(r.cangen) == 2 * CANGEN_FRAMES
    on_cmd = [d for i, d in r.cangen if i == CMD.frame_id]
    assert len(on_cmd) >= CANGEN_FRAMES
    mon, verdicts = replay(r)
    assert mon.rejects("ECU_FAN_COMMAND") == r.plant_summary["cmd_rejects"]
    assert mon.accepted("ECU_FAN_COMMAND") == r.plant_summary["cmd_accepted"]
    # every command frame the contract accepted: the ECU's, plus any random one that passed
    cangen_set = set(on_cmd)
    accepted = [(m, values) for m, (values, _) in zip(r.log, verdicts)
                if values is not None and m.arbitration_id == CMD.frame_id]
    accepted_fans = {round(v["FanVelocityCmd"], 2) for _, v in accepted}
    foreign_accepted = sum(bytes(m.data) in cangen_set for m, _ in accepted)
    crc_passed = sum(len(d) == 8 and d[7] == e2e_crc(CMD.frame_id, d) for d in on_cmd)
    print(f"[canutils] cangen: {len(on_cmd)} frames on 0x{CMD.frame_id:03X}, {crc_passed} with a valid CRC by "
          f"chance, {foreign_accepted} accepted by the contract; plant rejects {r.plant_summary['cmd_rejects']}")
    assert INJECTED_FAN_MPS not in accepted_fans
    before_kill = r.statuses(t1=r.marks["kill"])
    first_cmd = next(t for t, v in before_kill if not v["SafeFanActive"])
    for t, v in before_kill:
        if t < first_cmd:
            assert v["FanVelocityApplied"] == pytest.approx(r.safe_fan_mps)
        else:
            assert round(v["FanVelocityApplied"], 2) in accepted_fans | {round(r.safe_fan_mps, 2)}, v
    # no command timeout while the ECU lived, unless the contract's own stream had a 3-cycle gap
    stamps = [m.timestamp for m, _ in accepted if m.timestamp < r.marks["kill"]]
    if max(np.diff(stamps)) < 3 * r.cmd_cycle_s / r.rtf * 0.95:
        assert not any(v["SafeFanActive"] for t, v in before_kill if t > first_cmd)
    # the plant kept running through it: its clock advanced by 3+ command cycles after the flood
    after = r.statuses(r.marks["cangen_end"], r.marks["kill"])
    assert after and after[-1][1]["PlantTime"] - after[0][1]["PlantTime"] >= 3 * r.cmd_cycle_s


# ----------------------------------------------------------------------------- test 3

def test_kill_9_of_the_ecu_safe_fan_within_3_command_cycles(run):
    """kill -9 of the ECU (half a command cycle after its last command): the first PLANT_STATUS
    with SafeFanActive = CmdTimeoutActive = 1 applies the safe fan (30 m/s) within 3 command
    cycle times of the kill, in plant time (wall x real-time factor), never before the last
    command is 3 cycles old (the DBC's rule), at most one plant step plus the step's start
    lateness after that; it stays on the safe fan until the end."""
    r = run
    assert r.rc["ecu"] == -signal.SIGKILL
    t_kill = r.marks["kill"]
    cmds = r.frames(CMD, -math.inf, math.inf)
    assert cmds[-1].timestamp < t_kill, "a command after the kill"
    t_last = cmds[-1].timestamp
    after = r.statuses(t_kill)
    t_safe, first = next((t, v) for t, v in after if v["SafeFanActive"])
    assert first["CmdTimeoutActive"] == 1 and first["FanVelocityApplied"] == pytest.approx(r.safe_fan_mps)
    kill_to_safe = (t_safe - t_kill) * r.rtf
    last_to_safe = (t_safe - t_last) * r.rtf
    timeout = 3 * r.cmd_cycle_s
    rows = np.genfromtxt(r.out / "plant.csv", delimiter=",", names=True)
    p_last, p_safe = r.plant_time(t_last), first["PlantTime"]
    near = (rows["time_s"] >= p_last - 0.2) & (rows["time_s"] <= p_safe + 0.2)
    late_max_s = float(np.nanmax(rows["lateness_max_ms"][near])) / 1e3 * r.rtf    # plant seconds
    print(f"[canutils] kill -> safe fan {kill_to_safe:.3f} s plant time, last command -> safe {last_to_safe:.3f} s "
          f"(timeout {timeout:g} s, plant step {r.step_s:g} s, "
          f"step lateness there up to {late_max_s * 1e3 / r.rtf:.1f} ms)")
    assert kill_to_safe <= timeout
    # + the status frame's send after the step: 2 ms on the reference host, scaled by this machine's
    # speed now (a fixed 20 ms was 8 ms short in make test, the host suite beside the VM)
    assert timeout - 1e-4 <= last_to_safe <= timeout + r.step_s + late_max_s + budget(0.002) * r.rtf
    assert all(v["SafeFanActive"] and v["FanVelocityApplied"] == pytest.approx(r.safe_fan_mps)
               for t, v in after if t >= t_safe)
    assert all(not v["SafeFanActive"] for t, v in after if t < t_safe)
