"""``btms view``: the live web view decodes the bus with the project's receiver checks, keeps
bounded buffers, listens on 127.0.0.1 only, and -- in a real headless Chromium -- shows the
module temperature the bus carried within one sample."""
import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import can
import pytest
from _shared import budget, wait_until

from btms_hil.scenario import load_scenario
from btms_schema.scenario import RigConfig
from dbc import Packer
from dbc.buslog import open_bus_logger

pytest.importorskip("bokeh")

from btms_hil.view import MAX_PUSH_POINTS, VIEW_HOST, LiveBus, LogReplay, ViewServer, ViewState  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
#: flags for a closed network: no first-run, sync, component or QUIC traffic, a fresh profile
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--window-size=1400,900")
TEMP_LSB_C = 0.01          # PLANT_MEASUREMENTS.ModuleTemp scale in dbc/btms.dbc


def _plant_frames(n: int, *, dt_s: float = 0.1, t0_bus: float = 1000.0, speedup: float = 1.0,
                  full: bool = False):
    """n plant periods as the plant sends them (measurements, then PLANT_STATUS; ``full``: every
    100 ms message of the plant, as the rig's bus carries them), with the bus time stamps of a
    rig running ``speedup`` times faster than real time."""
    pk = Packer("PLANT")
    out = []
    for k in range(n):
        bus_s = t0_bus + k * dt_s / speedup
        temp = 30.0 + 0.037 * (k % 400)         # stays within the DBC range over long runs
        frames = [pk.pack("PLANT_MEASUREMENTS", ModuleTemp=temp, InletAirTemp=25.0, CellCurrent=0.5 * (k % 40))]
        if full:
            frames += [pk.pack("PLANT_BATTERY", SOC=0.8, BatteryPower=1000.0, TemperingPowerApplied=0.0),
                       pk.pack("TRIP_PREVIEW", VehicleSpeed=10.0, RoadGrade=0.0, TripOdometer=float(k)),
                       pk.pack("TRIP_HORIZON", HorizonPosition=float(k), HorizonSpeed=10.0, HorizonGrade=0.0)]
        frames.append(pk.pack("PLANT_STATUS", PlantTime=k * dt_s, FanVelocityApplied=24.0, SafeFanActive=0,
                              CmdTimeoutActive=0))
        out += [(f.to_message(timestamp=bus_s, channel="vcan0"), temp) for f in frames]
    return out


def test_decodes_with_the_receiver_checks_and_counts_rejects_per_message():
    state = ViewState(1.0)
    frames = _plant_frames(50)
    corrupted = 0
    for i, (msg, _) in enumerate(frames):
        if i in (21, 41):           # PLANT_STATUS frames with a flipped CRC bit: rejected, not data
            msg.data[7] ^= 0x01
            corrupted += 1
        state.on_message_received(msg)
    seen = {}
    pts = state.new_points(seen)["PLANT_MEASUREMENTS"]
    sent = [t for m, t in frames if m.arbitration_id == 272]
    # plotted from the first PLANT_STATUS on (plant time): every later measurement, to half an LSB
    assert len(pts["module_temp_c"]) == 49
    assert max(abs(a - b) for a, b in zip(pts["module_temp_c"], sent[1:])) <= TEMP_LSB_C / 2 + 1e-9
    # its plant time: the PLANT_STATUS before it plus the bus time since (the periods are 0.1 s apart)
    assert pts["time_s"] == pytest.approx([k * 0.1 for k in range(1, 50)], abs=1e-3)
    rows = {r["message"]: r for r in state.e2e_rows()}
    assert rows["PLANT_STATUS"]["rejects"]["crc"] == corrupted
    assert rows["PLANT_MEASUREMENTS"]["accepted"] == 50 and sum(rows["PLANT_MEASUREMENTS"]["rejects"].values()) == 0
    assert rows["ECU_FAN_COMMAND"]["state"] == "NODATA"
    assert state.new_points(seen) == {}            # nothing new since


def test_pushes_are_decimated_and_buffers_bounded_and_the_newest_point_is_kept():
    state = ViewState(1.0, ring=1000)
    frames = _plant_frames(3000, dt_s=0.1)
    for msg, _ in frames:
        state.on_message_received(msg)
    pts = state.new_points({})["PLANT_MEASUREMENTS"]
    assert len(pts["module_temp_c"]) <= MAX_PUSH_POINTS
    assert pts["module_temp_c"][-1] == pytest.approx(frames[-2][1], abs=TEMP_LSB_C / 2 + 1e-9)
    assert pts["time_s"][0] >= (3000 - 1000) * 0.1 - 1e-6          # older points rolled out of the ring


def test_the_real_time_factor_is_measured_from_plant_time():
    state = ViewState(None)
    for msg, _ in _plant_frames(40, speedup=10.0):
        state.on_message_received(msg)
    state.flush("end")
    assert state.realtime_factor == 10.0
    # at 10x PLANT_STATUS comes every 10 ms of bus time: none timed out under the 10x receiver
    assert {r["message"]: r for r in state.e2e_rows()}["PLANT_STATUS"]["timeouts"] == 0


def test_replays_a_log_at_speed_to_the_last_frame(tmp_path):
    log = tmp_path / "bus.blf"
    frames = _plant_frames(60, speedup=10.0)
    with open_bus_logger(log, channel="vcan0") as writer:
        for msg, _ in frames:
            writer.on_message_received(msg)
    state = ViewState(None)
    t0 = time.monotonic()
    rep = LogReplay(log, state, speed=2.0).start()
    rep.join(budget(10))
    took = time.monotonic() - t0
    assert state.finished.endswith("120 frames")
    assert state.latest("PLANT_MEASUREMENTS")["ModuleTemp"] == pytest.approx(frames[-2][1], abs=TEMP_LSB_C)
    assert took >= (59 * 0.01) / 2.0 * 0.9          # paced: 0.59 s of bus time at 2x, not as fast as it reads
    print(f"replay of 0.59 s at 2x took {took:.2f} s; load {open('/proc/loadavg').read().split()[0]}")


def _listening(port: int) -> list[str]:
    """Local addresses of the sockets listening on ``port`` (/proc/net/tcp{,6}, state 0A)."""
    out = []
    for name in ("tcp", "tcp6"):
        path = Path("/proc/net") / name
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            f = line.split()
            addr, p = f[1].rsplit(":", 1)
            if f[3] == "0A" and int(p, 16) == port:
                if name == "tcp":
                    out.append(socket.inet_ntop(socket.AF_INET, bytes.fromhex(addr)[::-1]))
                else:
                    out.append("v6:" + addr)
    return out


def test_listens_on_127_0_0_1_only():
    server = ViewServer(ViewState(1.0), port=0).start()
    try:
        assert _listening(server.port) == [VIEW_HOST]
        with urllib.request.urlopen(server.url, timeout=budget(10)) as r:
            assert r.status == 200 and b"bokeh" in r.read().lower()
    finally:
        server.close()


def test_cli_bad_input_is_one_line_exit_2(tmp_path, capsys):
    from btms_hil.cli import main

    (tmp_path / "bus.txt").write_text("")
    for args, says in (((str(tmp_path / "missing.blf"),), "no such bus log"),
                       ((str(tmp_path / "bus.txt"),), "allowed: .log"),
                       ((str(tmp_path / "missing.blf"), "--speed", "0"), "--speed"),
                       ((str(tmp_path / "x.log"), "--channel", "vcan1"), "a replay reads no bus"),
                       (("--netns-pid", "999999999"), "no such process"),
                       (("--scenario", str(tmp_path / "nope.yaml")), "cannot read scenario file"),
                       (("--channel", "btmsnone0"), "btmsnone0 is not available"),
                       (("--port", "70000"), "--port: 70000")):
        rc = main(["view", *args])
        err = capsys.readouterr().err
        assert rc == 2 and says in err and len(err.strip().splitlines()) == 1, (args, err)


def test_hil_view_listens_on_the_in_process_rigs_virtual_bus_and_refuses_netns(capsys):
    from btms_hil.hil import main as hil_main
    from btms_hil.view import attach_rig

    channel = f"btms-view-hil-{os.getpid()}"
    scn = load_scenario("udds_warm_nmpc").replace(rig={"channel": channel, "realtime_factor": 10.0,
                                                       "command_period_s": 2.0})
    taken = ViewServer(ViewState(1.0), port=0).start()
    server = attach_rig(scn, in_process=True, port=taken.port)       # a port in use: another one
    taken.close()
    assert server.port != taken.port
    tx = can.Bus(interface="virtual", channel=channel)
    try:
        frames = _plant_frames(5, speedup=10.0)
        for msg, _ in frames:
            tx.send(msg)
        got = wait_until(lambda: server.state.latest("PLANT_MEASUREMENTS"), 20)
        assert got, f"nothing decoded: {server.state.frames} frames read"
        assert got["ModuleTemp"] == pytest.approx(frames[-2][1], abs=TEMP_LSB_C)
        assert server.state.realtime_factor == 10.0          # the rig's, not measured
        assert server.state.monitor.cycle_time_s("ECU_STATUS") == 2.0     # the ECU's frames: once per sample
    finally:
        server.close()
        tx.shutdown()
    capsys.readouterr()
    assert hil_main(["demo", "--netns", "--view"]) == 2
    err = capsys.readouterr().err
    assert "--view" in err and "--netns-pid" in err and len(err.strip().splitlines()) == 1


def test_btms_help_does_not_import_bokeh():
    r = subprocess.run([sys.executable, "-c", "import sys, btms_hil.cli, btms_hil.view; "
                        "print(any(m.split('.')[0] in ('bokeh', 'tornado') for m in sys.modules))"],
                       cwd=ROOT, capture_output=True, text=True, timeout=budget(60))
    assert r.stdout.strip() == "False", r.stderr


# ------------------------------------------------------------------ a real browser

#: the text shown in an element anywhere in the page: Bokeh renders into shadow roots, so the root
#: holding it is searched for once and kept (a full search per poll would load a starved browser)
JS_TEXT = """const sel = arguments[0];
  function rootOf(root) { if (root.querySelector(sel)) return root;
    for (const n of root.querySelectorAll('*')) if (n.shadowRoot) { const r = rootOf(n.shadowRoot); if (r) return r; }
    return null; }
  window.btmsRoots = window.btmsRoots || {};
  let root = window.btmsRoots[sel];
  if (!root || !root.isConnected || !root.querySelector(sel)) root = window.btmsRoots[sel] = rootOf(document);
  const e = root && root.querySelector(sel); return e ? e.textContent : null;"""
JS_CANVASES = """function count(root) { let n = root.querySelectorAll('canvas').length;
  for (const e of root.querySelectorAll('*')) if (e.shadowRoot) n += count(e.shadowRoot); return n; }
  return count(document);"""
#: the module temperatures the browser's plot holds (its ColumnDataSource)
JS_PLOTTED = """for (const m of Bokeh.documents[0].all_models)
  if (m.type == 'ColumnDataSource' && m.data.module_temp_c) return Array.from(m.data.module_temp_c);
  return null;"""


@pytest.mark.skipif(not (CHROMIUM.exists() and CHROMEDRIVER.exists()),
                    reason="no chromium/chromium-driver: launch_scripts/test-deps.sh installs them")
def test_headless_chromium_shows_the_bus_temperature_within_one_sample():
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service

    channel = f"btms-view-test-{os.getpid()}"
    state = ViewState(1.0, source="test")
    live = LiveBus(RigConfig(interface="virtual", channel=channel), state)      # the live path: a bus reader
    server = ViewServer(state, port=0).start()
    tx = can.Bus(interface="virtual", channel=channel)
    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for flag in CHROMIUM_FLAGS:
        opts.add_argument(flag)
    profile = tempfile.mkdtemp(prefix="btms-view-chromium-")
    opts.add_argument(f"--user-data-dir={profile}")
    t0 = time.monotonic()
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=opts)
    try:
        # reference seconds scaled by the speed now (two CPU burners beside make test starved the
        # renderer past a fixed 30 s script timeout)
        driver.set_page_load_timeout(budget(20))
        driver.set_script_timeout(budget(30))
        from selenium.common.exceptions import TimeoutException

        try:
            driver.get(server.url)
        except TimeoutException:        # a renderer starved by a loaded host: one more try, still bounded
            driver.get(server.url)
        assert wait_until(lambda: driver.execute_script(JS_CANVASES) >= 5, 20), "the plots did not render"
        sent, lags = [], []
        for k, (msg, temp) in enumerate(_plant_frames(8)):
            msg.timestamp = time.time()
            tx.send(msg)
            if msg.arbitration_id != 272:
                continue
            want = f"{round(temp / TEMP_LSB_C) * TEMP_LSB_C:.2f}"
            allowed = {want} | ({sent[-1]} if sent else {"--"})
            t_sent = time.monotonic()
            shown = []

            def current(shown=shown, want=want):
                v = driver.execute_script(JS_TEXT, "#module-temp-c")
                shown.append(v)
                return v == want

            assert wait_until(current, 10), f"sample {k // 2}: the page shows {shown[-1]}, the bus carried {want}"
            lags.append(time.monotonic() - t_sent)
            # within one sample: while it waited, the page showed this sample or the one before
            assert set(shown) <= allowed, (k, want, set(shown))
            sent.append(want)
        plotted = driver.execute_script(JS_PLOTTED)
        # the plot holds every sample the bus carried from the first PLANT_STATUS (the time axis) on
        assert [f"{v:.2f}" for v in plotted] == sent[1:]
        # a 10x rig's traffic for 3 s (5 plant messages per 10 ms): the page catches up to its last sample
        burst = _plant_frames(300, speedup=10.0, full=True)
        before, start = state.frames, time.monotonic()
        for i, (msg, _) in enumerate(burst):
            ahead = start + (i // 5) * 0.01 - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)
            msg.timestamp = time.time()
            tx.send(msg)
        sent_s = time.monotonic() - start
        decoded_then = state.frames - before
        last = f"{burst[-5][1]:.2f}"
        assert wait_until(lambda: driver.execute_script(JS_TEXT, "#module-temp-c") == last, 20), "fell behind"
        caught_up_s = time.monotonic() - start - sent_s
        print(f"page {time.monotonic() - t0:.1f} s, display lag per sample max {max(lags):.2f} s "
              f"(refresh {1000 * 0.2:.0f} ms); {len(burst)} frames of a 10x rig sent in {sent_s:.2f} s, "
              f"{decoded_then} decoded by then, shown {caught_up_s:.2f} s after the last; "
              f"load {open('/proc/loadavg').read().split()[0]}")
    finally:
        driver.quit()
        server.close()
        live.stop()
        tx.shutdown()
