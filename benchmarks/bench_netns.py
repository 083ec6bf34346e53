#!/usr/bin/env python
"""The udp_multicast rig in a private network namespace against a bare python-can ping-pong.

    .venv/bin/python benchmarks/bench_netns.py --stages --json benchmarks/netns_results.json   # whole UDDS (~3 min)
    .venv/bin/python benchmarks/bench_netns.py --quick                               # 30 s of UDDS, ~20 s

Everything runs inside one private network namespace (btms_hil.netns: only ``lo``), the way
``btms hil --netns`` runs the rig:

1. **bare ping-pong**: two OS processes on python-can's ``udp_multicast``; the pinger sends a
   frame, the echo process sends it back under another ID, ``N`` times (one every 1 ms).  The
   pinger measures the round trip (send -> reply received, two hops); the echo process its own
   receive-to-send time (kernel receive time stamp -> after ``send``), the part of a round trip
   one node adds.  Twice: the echo calling ``recv`` itself (``direct``), and the echo built like
   the ECU node -- a python-can Notifier thread hands each frame through a queue to the main
   thread, which sends (``notifier``): that difference is the hand-off's cost.
2. **the rig**: ``btms hil --netns`` machinery (plant and ECU as two OS processes, the launcher
   recording) on the whole UDDS with the 10 ms plant step at 10x real time and the rule-based
   thermostat (its step costs microseconds, so the solver stays out of the measurement).  From
   the run: plant overruns, the ECU's round trip (receive time stamp of the sample's
   PLANT_STATUS -> its ECU_FAN_COMMAND sent) p50, the solver turnaround p50, and the rig's own
   overhead per sample, round trip minus turnaround, p50 -- as a multiple of the bare ping-pong
   round trip p50 (issue 11's target: within 3x) and of the bare echo's receive-to-send p50
   (the same span without the rig); the application's share (step wall minus turnaround) is
   split off.

``--stages`` adds where the time goes: the nodes' BTMS_STAGE_TRACE records of each sample's path
through the ECU (kernel receive stamp, receive check, sampling rule, loop, application, pack,
send) and of each plant step (lateness, command, frames, CSV row, physics), p50/p99 per stage.
The rig runs with ``btms hil --pin-cpus`` (plant and ECU on a CPU each, the default on two or more CPUs;
``--no-pin``: ``--no-pin-cpus``).

Timings are printed with the machine load (os.getloadavg) and written as JSON for
benchmarks/render.py (the README's netns block); nothing is asserted.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

PING_ID, PONG_ID, FILLER_ID = 0x7A0, 0x7A1, 0x7A2
BURST = 5              # frames the plant sends before each PLANT_STATUS (MEASUREMENTS ... DIAG)
RIG_SCENARIO = "udds_rule_based"
RIG_FACTOR = 10.0
PLANT_STEP_S = 0.01

ECHO = r'''
import json, queue, sys, threading, time
import can
group, port, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3]
bus = can.Bus(interface="udp_multicast", channel=group, port=port,
              can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in (%d, %d)])
spans = []
def echo(msg):
    if msg.arbitration_id != %d:
        return                          # a burst frame: received, not answered
    bus.send(can.Message(arbitration_id=%d, data=msg.data, is_extended_id=False))
    spans.append(time.time() - msg.timestamp)      # kernel receive stamp -> sent (same clock)
print("ready", flush=True)
if mode == "direct":
    while (msg := bus.recv(3.0)) is not None:
        echo(msg)
else:                                   # the ECU node's structure: Notifier thread -> queue -> main thread
    q = queue.SimpleQueue()
    class L(can.Listener):
        def on_message_received(self, msg):
            q.put(msg)
    notifier = can.Notifier(bus, [L()], timeout=0.05)
    while True:
        try:
            msg = q.get(timeout=3.0)
        except queue.Empty:
            break
        echo(msg)
    notifier.stop()
bus.shutdown()
print(json.dumps(spans[1:]))            # the first one waited for the pinger to start
''' % (PING_ID, FILLER_ID, PING_ID, PONG_ID)

RECORDER = r'''
import sys
import can
bus = can.Bus(interface="udp_multicast", channel=sys.argv[1], port=int(sys.argv[2]))
print("ready", flush=True)
n = 0
while bus.recv(3.0) is not None:
    n += 1
bus.shutdown()
print(n)
'''


def _pct(xs, q) -> float:
    return float(np.percentile(np.asarray(xs, float), q)) if len(xs) else float("nan")


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def ping_pong(n: int, mode: str, group: str, port: int, *, burst: int = 0) -> dict:
    """``n`` round trips between this process and an echo process (``mode`` direct/notifier).
    ``burst`` > 0: the rig's traffic pattern -- each ping follows ``burst`` frames the echo
    receives but does not answer, and a third process records every frame (the launcher)."""
    import can

    echo = subprocess.Popen([sys.executable, "-c", ECHO, group, str(port), mode], stdout=subprocess.PIPE, text=True)
    assert echo.stdout.readline().strip() == "ready"
    recorder = None
    if burst:
        recorder = subprocess.Popen([sys.executable, "-c", RECORDER, group, str(port)], stdout=subprocess.PIPE,
                                    text=True)
        assert recorder.stdout.readline().strip() == "ready"
    bus = can.Bus(interface="udp_multicast", channel=group, port=port,
                  can_filters=[{"can_id": PONG_ID, "can_mask": 0x7FF, "extended": False}])
    load = _load()
    rtts, lost = [], 0
    try:
        for k in range(n + 1):
            for _ in range(burst):
                bus.send(can.Message(arbitration_id=FILLER_ID, data=bytes(8), is_extended_id=False))
            t0 = time.perf_counter()
            bus.send(can.Message(arbitration_id=PING_ID, data=k.to_bytes(8, "little"), is_extended_id=False))
            reply = bus.recv(1.0)
            t1 = time.perf_counter()
            if reply is None:
                lost += 1
            elif k:                          # the first includes the echo's start
                rtts.append(t1 - t0)
            time.sleep(0.001)
    finally:
        bus.shutdown()
    spans = json.loads(echo.communicate(timeout=30)[0].strip().splitlines()[-1])
    recorded = int(recorder.communicate(timeout=30)[0].strip().splitlines()[-1]) if recorder else None
    return {"mode": mode + (f"+burst{burst}+recorder" if burst else ""), "frames": n, "recorded": recorded,
            "lost": lost, "load": load,
            "rtt_p50_s": _pct(rtts, 50), "rtt_p99_s": _pct(rtts, 99),
            "echo_p50_s": _pct(spans, 50), "echo_p99_s": _pct(spans, 99)}


def cpu_stall_us() -> int | None:
    """Pressure stall information: microseconds during which some runnable task waited for a CPU
    (/proc/pressure/cpu 'some total'); None where the kernel has no PSI."""
    try:
        line = Path("/proc/pressure/cpu").read_text().splitlines()[0]
    except (OSError, IndexError):
        return None
    return int(line.rsplit("total=", 1)[1])


def cpu_jiffies() -> dict[str, tuple[int, int]] | None:
    """Per CPU of /proc/stat ('cpu', 'cpu0', ...): (steal, total) in clock ticks.  Steal is time
    the hypervisor ran something else while this vCPU wanted to run: what no software in the
    guest can win back.  None where there is no /proc/stat."""
    try:
        lines = Path("/proc/stat").read_text().splitlines()
    except OSError:
        return None
    out = {}
    for line in lines:
        if not line.startswith("cpu"):
            break
        name, *ticks = line.split()
        vals = [int(x) for x in ticks[:8]]
        out[name] = (vals[7] if len(vals) > 7 else 0, sum(vals))
    return out


def plant_cpu() -> int:
    """The CPU ``btms hil --pin-cpus`` gives the plant (dbc.node_runtime.node_cpus)."""
    from dbc.node_runtime import node_cpus

    return (node_cpus(required=False) or (0,))[0]


def steal_share(before, after, cpu: str = "cpu") -> float | None:
    """The share of ``cpu``'s ticks between two :func:`cpu_jiffies` the hypervisor stole."""
    if not before or not after or cpu not in before or cpu not in after:
        return None
    dsteal, dtotal = (a - b for a, b in zip(after[cpu], before[cpu]))
    return dsteal / dtotal if dtotal > 0 else None


def rig(duration_s: float, out: Path, pin_cpus: bool = True, *, step_s: float = PLANT_STEP_S,
        factor: float = RIG_FACTOR, rt_priority: int = 0, burners: int = 0, scenario: str = RIG_SCENARIO) -> dict:
    """``btms hil --netns`` (we are inside the namespace already) on UDDS, rule-based thermostat;
    ``burners`` CPU-bound processes (``yes > /dev/null``) beside it for the run."""
    import yaml

    from btms_hil.hil import read_csv
    from btms_hil.scenario import load_scenario

    scn = load_scenario(scenario)
    data = scn.mapping()
    data["plant"] = dict(data["plant"], step_s=step_s)
    data["rig"] = dict(data["rig"], realtime_factor=factor)
    if duration_s:
        data["duration_s"] = duration_s
    for key in ("cycle", "control_model"):        # packaged names stay names; files absolute
        if data.get(key) and scn.resolve(data[key]).exists():
            data[key] = str(scn.resolve(data[key]).resolve())
    path = out / "scenario.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    burn = [subprocess.Popen(["yes"], stdout=subprocess.DEVNULL) for _ in range(burners)]
    load = _load()
    stall0, ticks0 = cpu_stall_us(), cpu_jiffies()
    t0 = time.perf_counter()
    try:
        rc = subprocess.run([sys.executable, "-m", "btms_hil.cli", "hil", str(path), "--netns", "--quiet", "--out",
                             str(out / "run"), *(["--pin-cpus"] if pin_cpus else ["--no-pin-cpus"]),
                             *(["--rt-priority", str(rt_priority)] if rt_priority else [])], cwd=ROOT,
                            stdout=subprocess.DEVNULL).returncode
        if rc not in (0, 4):                     # 4: complete, its verdict INVALID (recorded in hil.json)
            raise subprocess.CalledProcessError(rc, "btms hil --netns")
    finally:
        for b in burn:
            b.kill()
            b.wait()
    wall = time.perf_counter() - t0
    stall1, ticks1 = cpu_stall_us(), cpu_jiffies()
    run = out / "run"
    rep = json.loads((run / "hil.json").read_text())
    ecu = read_csv(run / "ecu.csv")
    ok = ecu["meas_valid"] > 0.5
    rt, ta, sw = ecu["round_trip_s"][ok], ecu["turnaround_s"][ok], ecu["step_wall_s"][ok]
    plant = json.loads((run / "plant_summary.json").read_text())
    h = rep["hil"]
    return {"scenario": scenario, "controller": data.get("controller", {}).get("type", "rule_based")
            if isinstance(data.get("controller"), dict) else "rule_based", "cycle": scn.cycle, "pin_cpus": pin_cpus,
            "plant_time_s": plant["plant_time_s"], "realtime_factor": factor, "plant_step_s": step_s,
            "rt_priority": rt_priority, "burners": burners, "safe_fan_steps": plant["safe_fan_steps"],
            "lateness_max_ms": plant["lateness_max_ms"], "samples_without_measurements": int((~ok).sum()),
            "bus": rep["run"]["bus"], "mode": rep["run"]["mode"], "wall_s": wall, "load": load,
            "load_end": _load(), "plant_wall_s": plant["wall_s"],
            # share of the run's wall time in which some task on this host waited for a CPU
            "cpu_stall_share": None if stall0 is None else (stall1 - stall0) * 1e-6 / wall,
            # share of the plant's CPU (all CPUs when not pinned) the hypervisor took away
            "steal_share": steal_share(ticks0, ticks1, f"cpu{plant_cpu()}" if pin_cpus else "cpu"),
            "achieved_factor": plant["plant_time_s"] / plant["wall_s"], "plant_finished": plant["finished"],
            "plant_overruns": h["plant_overruns"], "plant_steps": h["plant_steps"],
            "plant_overrun_episodes": h["plant_overrun_episodes"],
            "lateness_p99_ms": h["lateness_p99_ms"], "samples": int(ok.sum()),
            "round_trip_p50_s": _pct(rt, 50), "round_trip_p99_s": _pct(rt, 99),
            "turnaround_p50_s": _pct(ta, 50), "overhead_p50_s": _pct(rt - ta, 50),
            "overhead_p99_s": _pct(rt - ta, 99), "app_overhead_p50_s": _pct(sw - ta, 50),
            "outside_app_p50_s": _pct(rt - sw, 50), "cmd_rejects": h["cmd_rejects"],
            "meas_rejects": h["meas_rejects"], "max_abs_temp_diff_k": rep["comparison"]["max_abs_temp_diff_k"],
            "bus_log_ok": rep["bus_log_ok"], "bus_log_problems": rep.get("bus_log_problems", [])[:20],
            "cpu_costs_s": frame_costs(run / scn.rig.bus_log),
            "pack_wall_s": cold_costs(),
            **({"stages": stages(run)} if (run / "ecu_stages.csv").exists() else {})}


#: (label, later column, earlier column) of the ECU's path of one sample (ecu_ctrl.node.TRACE_COLUMNS)
ECU_STAGES = (("kernel stamp -> rx callback", "callback", "stamp"), ("E2E check + decode", "checked", "callback"),
              ("sampling rule -> queue put", "put", "checked"), ("queue put -> main thread got", "got", "put"),
              ("main: checks, sample assembled", "assembled", "got"), ("application step", "stepped", "assembled"),
              ("pack", "packed", "stepped"), ("bus.send", "sent", "packed"), ("total: stamp -> sent", "sent", "stamp"))
#: the plant's step (plant_sim.node.TRACE_COLUMNS)
PLANT_STAGES = (("wake-up lateness", "woke", "deadline"), ("command + measurement", "chosen", "woke"),
                ("frames (pack + send)", "sent", "chosen"), ("CSV row", "recorded", "sent"),
                ("physics", "stepped", "recorded"), ("total: deadline -> done", "stepped", "deadline"))


def _read_stages(path: Path) -> dict[str, np.ndarray]:
    rows = path.read_text().splitlines()
    cols = rows[0].split(",")
    a = np.array([[float(v) for v in r.split(",")] for r in rows[1:]], float).reshape(-1, len(cols))
    return {c: a[:, i] for i, c in enumerate(cols)}


def stages(run: Path) -> dict:
    """p50/p99 (s) of each stage of the ECU's sample path and of the plant's step, from the nodes'
    BTMS_STAGE_TRACE files; the plant's also for its overrun steps alone."""
    e, p = _read_stages(run / "ecu_stages.csv"), _read_stages(run / "plant_stages.csv")
    out = {"ecu": {}, "plant": {}, "plant_overrun_steps": {}}

    def p50_p99(d):                             # None where there is nothing to rank (strict JSON)
        return [_pct(d, 50), _pct(d, 99)] if len(d) else None

    for label, b, a in ECU_STAGES:
        out["ecu"][label] = p50_p99(e[b] - e[a])
    out["ecu"]["share of samples the main thread was already waiting"] = float(np.mean(e["wait"] < e["put"]))
    out["ecu"]["samples"] = int(len(e["k"]))
    wall_step = float(np.median(np.diff(p["deadline"]))) if len(p["deadline"]) > 1 else float("nan")
    over = p["stepped"] > p["deadline"] + wall_step
    for label, b, a in PLANT_STAGES:
        d = p[b] - p[a]
        out["plant"][label] = p50_p99(d)
        out["plant_overrun_steps"][label] = p50_p99(d[over])
    out["plant"]["of it packing"] = p50_p99(p["pack_s"])
    later = p["frames"][p["k"] > 0]                   # step 0 sends every frame (the start-up burst)
    out["plant"]["most frames in one step after step 0"] = int(later.max()) if len(later) else 0
    out["plant"]["steps with more than one frame"] = int((later > 1).sum())
    out["plant"]["steps"], out["plant"]["overrun steps"] = int(len(p["k"])), int(over.sum())
    return out


def frame_costs(log: Path, n: int = 2000) -> dict:
    """CPU time (thread time, median of ``n``) of the per-frame work on the rig's paths, on the
    run's own frames (its bus log): the ECU's receive check of each plant frame (E2E check +
    decode, ``MessageMonitor.check_message``, on the ECU's receive thread), the packing of a
    frame (``Packer.pack`` + ``to_message``) and one ``udp_multicast`` send."""
    import can

    from dbc import MessageMonitor, Packer, load_database

    db = load_database(None)
    frames: dict[str, can.Message] = {}
    for msg in can.LogReader(str(log)):
        try:
            frames.setdefault(db.get_message_by_frame_id(msg.arbitration_id).name, msg)
        except KeyError:
            continue
    out = {}

    def cpu(fn) -> float:
        ts = []
        for _ in range(n):
            t0 = time.thread_time()
            fn()
            ts.append(time.thread_time() - t0)
        return float(np.median(ts))

    mon = MessageMonitor("ECU", db, realtime_factor=RIG_FACTOR)
    for name, msg in frames.items():
        if "ECU" in db.get_message_by_name(name).receivers:
            out[f"check {name}"] = cpu(lambda m=msg: mon.check_message(m))
    ecu, plant = Packer("ECU", db), Packer("PLANT", db)
    out["pack ECU_FAN_COMMAND"] = cpu(lambda: ecu.pack("ECU_FAN_COMMAND", FanVelocityCmd=12.0, TemperingPowerCmd=0.0,
                                                       ControllerMode=1, ControlStep=7).to_message())
    out["pack PLANT_MEASUREMENTS"] = cpu(lambda: plant.pack("PLANT_MEASUREMENTS", ModuleTemp=30.0,
                                                            InletAirTemp=25.0, CellCurrent=10.0).to_message())
    from btms_hil.netns import run_group

    group, port = run_group(f"bench-netns-send-{os.getpid()}")
    bus = can.Bus(interface="udp_multicast", channel=group, port=port)
    msg = frames.get("ECU_FAN_COMMAND") or next(iter(frames.values()))
    out["udp_multicast send"] = cpu(lambda: bus.send(msg))
    bus.shutdown()
    return out


def cold_costs(n: int = 20) -> dict:
    """Wall time of one ECU_FAN_COMMAND pack (the ECU's per-sample work in miniature) in a loop,
    and as the first call after sleeping 1 ms (the plant's step) and 100 ms (the ECU's sample at
    10x): code that runs once per period runs out of cold caches, and on a shared VM that costs
    several times its CPU time in a loop."""
    from dbc import Packer

    pk = Packer("ECU", None)

    def pack():
        pk.pack("ECU_FAN_COMMAND", FanVelocityCmd=12.0, TemperingPowerCmd=0.0, ControllerMode=1,
                ControlStep=7).to_message()

    out = {}
    for label, gap_s in (("in a loop", 0.0), ("after 1 ms asleep", 0.001), ("after 100 ms asleep", 0.1)):
        ts = []
        for _ in range(n):
            if gap_s:
                time.sleep(gap_s)
            else:
                pack()
            t0 = time.perf_counter()
            pack()
            ts.append(time.perf_counter() - t0)
        out[label] = float(np.median(ts))
    return out


def host() -> dict:
    import can

    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = None
    return dict(machine=platform.machine(), cpus=os.cpu_count(), python=platform.python_version(),
                python_can=can.__version__, kernel=platform.release(), commit=commit)


def measure(quick: bool, rig_only_s: float = 0.0, pin_cpus: bool = True, **rig_kw) -> dict:
    from btms_hil.netns import run_group

    if rig_only_s or rig_kw:
        data = {"quick": True, "load_start": _load(), "host": host()}
        with tempfile.TemporaryDirectory(prefix="bench-netns-") as tmp:
            data["rig"] = rig(rig_only_s, Path(tmp), pin_cpus, **rig_kw)
        data["load_end"] = _load()
        return data
    group, port = run_group(f"bench-netns-{os.getpid()}")
    n = 500 if quick else 5000
    data = {"schema": 1, "quick": quick, "started": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "command": "benchmarks/bench_netns.py" + (" --quick" if quick else " --json benchmarks/netns_results.json"),
            "host": host(), "load_start": _load(),
            "ping_pong": [ping_pong(n, mode, group, port) for mode in ("direct", "notifier")]
            + [ping_pong(n, "notifier", group, port, burst=BURST)]}
    with tempfile.TemporaryDirectory(prefix="bench-netns-") as tmp:
        data["rig"] = rig(30.0 if quick else 0.0, Path(tmp), pin_cpus)
    data["load_end"] = _load()
    bare = data["ping_pong"][0]
    r = data["rig"]
    data["overhead_over_ping_pong_p50"] = r["overhead_p50_s"] / bare["rtt_p50_s"]
    data["overhead_over_echo_p50"] = r["overhead_p50_s"] / bare["echo_p50_s"]
    return data


def report(d: dict) -> list[str]:
    us = lambda s: f"{s * 1e6:.0f} µs"          # noqa: E731
    out = [f"# load average {d['load_start']} -> {d['load_end']} ({d['host']['cpus']} CPUs), python-can "
           f"{d['host']['python_can']}, inside a private network namespace (only lo)"]
    for p in d.get("ping_pong", []):
        out.append(f"bare ping-pong ({p['mode']}) {p['frames']} frames, lost {p['lost']}: round trip p50 "
                   f"{us(p['rtt_p50_s'])}, p99 {us(p['rtt_p99_s'])}; echo receive-to-send p50 "
                   f"{us(p['echo_p50_s'])}, p99 {us(p['echo_p99_s'])} (load {p['load'][0]:.2f})")
    r = d["rig"]
    for node, st in r.get("stages", {}).items():
        out.append(f"  stages {node} (p50 / p99):")
        out += [f"    {k:52s} " + (f"{us(v[0]):>8s} / {us(v[1]):>8s}" if isinstance(v, list) else
                                   "-" if v is None else f"{v:g}") for k, v in st.items()]
    out += [f"rig: {r['scenario']} ({r['plant_time_s']:.0f} s of {r['cycle']}), {r['plant_step_s'] * 1e3:g} ms "
            f"plant step at {r['realtime_factor']:g}x{' (--pin-cpus)' if r.get('pin_cpus') else ''} "
            f"({r['achieved_factor']:.2f}x achieved, finished "
            f"{r['plant_finished']}), {r['bus']}, load {r['load'][0]:.2f} -> {r['load_end'][0]:.2f}, some task "
            f"waited for a CPU {100 * (r['cpu_stall_share'] or float('nan')):.0f} % of the time (PSI), steal "
            f"{100 * (r.get('steal_share') or float('nan')):.1f} % of the plant's CPU",
            f"  plant overruns {r['plant_overruns']} of {r['plant_steps']} steps in "
            f"{r.get('plant_overrun_episodes')} episodes, lateness p99 "
            f"{r['lateness_p99_ms']:.2f} ms, max {r.get('lateness_max_ms', float('nan')):.2f} ms; rejects cmd "
            f"{r['cmd_rejects']} meas {r['meas_rejects']}; safe-fan steps {r.get('safe_fan_steps')}; "
            f"ECU samples without measurements {r.get('samples_without_measurements')}; "
            f"SCHED_FIFO {r.get('rt_priority') or 'off'}, burners {r.get('burners', 0)}; bus log ok "
            f"{r['bus_log_ok']}",
            f"  {r['samples']} samples: round trip p50 {us(r['round_trip_p50_s'])} (p99 {us(r['round_trip_p99_s'])}), "
            f"turnaround p50 {us(r['turnaround_p50_s'])}, overhead (round trip - turnaround) p50 "
            f"{us(r['overhead_p50_s'])} (p99 {us(r['overhead_p99_s'])})",
            f"  of it: application around the controller p50 {us(r['app_overhead_p50_s'])}, receive + hand-off + "
            f"send p50 {us(r['outside_app_p50_s'])}",
            "  CPU per call (thread time, median): " + ", ".join(f"{k} {us(v)}" for k, v in r["cpu_costs_s"].items()),
            "  one pack (wall, median): " + ", ".join(f"{k} {us(v)}" for k, v in r.get("pack_wall_s", {}).items())]
    if "overhead_over_ping_pong_p50" in d:
        out.append(f"overhead p50 / bare ping-pong round trip p50 = {d['overhead_over_ping_pong_p50']:.1f}x (target "
                   f"<= 3x); / bare echo receive-to-send p50 = {d['overhead_over_echo_p50']:.1f}x")
    return out


def run_inside_netns(script: Path, argv, rt_priority: int = 0) -> int | None:
    """Outside a private network namespace: run ``script`` with the same arguments inside one
    (btms_hil.netns, as ``btms hil --netns``) and return its exit status (2 where none can be
    made, or SCHED_FIFO cannot be had in it); inside: None, measure here."""
    from btms_hil import netns

    if netns.inside():
        return None
    why = netns.unavailable() or (rt_priority and netns.rt_priority_problem())
    if why:
        print(f"{script.name}: no private network namespace here: {why}", file=sys.stderr)
        return 2
    return subprocess.call(netns.netns_argv([sys.executable, str(script.resolve()),
                                             *(sys.argv[1:] if argv is None else argv)]), cwd=ROOT)


def write_results(path: Path | None, data: dict) -> None:
    """The benchmark's numbers as strict JSON (the README's blocks are rendered from it)."""
    if path:
        path.write_text(json.dumps(data, indent=1, sort_keys=True, allow_nan=False) + "\n")
        print(f"# written to {path}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="500 pings, 30 s of UDDS (seconds, not minutes)")
    ap.add_argument("--json", type=Path, help="write the numbers here (benchmarks/netns_results.json for the README)")
    ap.add_argument("--stages", action="store_true",
                    help="also time each stage of the ECU's sample path and of the plant's step (the nodes' "
                         "BTMS_STAGE_TRACE records) and print their p50/p99")
    ap.add_argument("--rig-only", type=float, default=0.0, metavar="S",
                    help="only the rig, on S seconds of UDDS (no ping-pong; for the stage timings)")
    ap.add_argument("--no-pin", action="store_true", help="the rig with btms hil --no-pin-cpus")
    ap.add_argument("--step", type=float, help=f"plant step in s (default {PLANT_STEP_S:g}; rig only)")
    ap.add_argument("--factor", type=float, help=f"real-time factor (default {RIG_FACTOR:g}; rig only)")
    ap.add_argument("--rt-priority", type=int, default=0, metavar="N", help="btms hil --rt-priority N (rig only)")
    ap.add_argument("--scenario", help=f"the rig's scenario (default {RIG_SCENARIO}; rig only)")
    ap.add_argument("--burners", type=int, default=0, metavar="N",
                    help="N CPU burners (yes > /dev/null) beside the rig for its run (rig only)")
    args = ap.parse_args(argv)
    from dbc.node_runtime import STAGE_TRACE_ENV

    if args.stages:
        os.environ[STAGE_TRACE_ENV] = "1"          # inherited by the launcher and its nodes

    rc = run_inside_netns(Path(__file__), argv, args.rt_priority)
    if rc is not None:
        return rc
    rig_kw = {k: v for k, v in (("step_s", args.step), ("factor", args.factor), ("scenario", args.scenario)) if v}
    rig_kw.update({k: v for k, v in (("rt_priority", args.rt_priority), ("burners", args.burners)) if v})
    data = measure(args.quick, args.rig_only, not args.no_pin, **rig_kw)
    data["command"] = " ".join(["benchmarks/bench_netns.py", *(sys.argv[1:] if argv is None else argv)])
    print("\n".join(report(data)))
    write_results(args.json, data)
    return 0


if __name__ == "__main__":
    sys.exit(main())
