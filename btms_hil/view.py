"""A live web view of the rig's bus or of a bus log, decoded with the DBC, on 127.0.0.1 only.

    btms view                                  # attach to socketcan vcan0 (--interface/--channel, --scenario)
    btms view --netns-pid PID                  # a running `btms hil --netns`: its udp_multicast group
    btms view runs/X/bus.blf --speed 10        # replay any bus log (.log .asc .blf .trc .mf4)
    btms hil SCENARIO --in-process --view      # the in-process rig, one more listener on its bus
    btms hil SCENARIO --in-process --view --xcp   # ... and the ECU's XCP measurements and calibration
    btms view --xcp                            # a live bus, with the XCP panel (btms_hil.xcp_panel)

Library: Bokeh server (the one Dask's dashboard is built on): its ColumnDataSource ``stream`` with
``rollover`` pushes only the new points over one websocket and bounds the browser's buffer, the
server runs on tornado inside this process (a thread beside the rig, no second process), and it
needs no JavaScript build.  Panel would add a layer over the same Bokeh; Dash (Flask + Plotly)
and NiceGUI (FastAPI) pull in a second web stack for the same plots.

Every frame goes through the project's receiver checks (:class:`dbc.MessageMonitor`, E2E profile
1: DLC, CRC, counter, ranges) as a node would see it, on the bus's reader thread; the accepted
values land in bounded ring buffers (:data:`RING_POINTS` per message) and each browser session
pulls what is new every :data:`UPDATE_S` (5 Hz), decimated to at most :data:`MAX_PUSH_POINTS`
per message, so a 10x run never queues up behind the page.  The time axis is plant time (the
last PLANT_STATUS.PlantTime, advanced by bus time times the real-time factor).
"""
from __future__ import annotations

import argparse
import collections
import math
import os
import socket
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import can

from btms_schema import ConfigError, RigError
from dbc import MessageMonitor, load_database, message_names
from dbc.bus import UDP_GROUP
from dbc.node_runtime import EXIT_USAGE, ArgumentParser

#: the only address the view listens on: a bench view is not a network service
VIEW_HOST = "127.0.0.1"
DEFAULT_PORT = 5006               # Bokeh's own default
UPDATE_S = 0.2                    # browser refresh: 5 Hz
RING_POINTS = 20000               # per message, server and browser side (UDDS at 10 Hz: 1369 s)
MAX_PUSH_POINTS = 250             # per message and refresh: decimated beyond
READER_POLL_S = 0.02              # live bus: frames read in batches (dbc.node_runtime.PollingReader)
TEMP_LIMIT_C = 40.0               # the thesis's module temperature limit (btms_hil.results.RunRecord)

#: plotted signals: message -> ((key, signal, scale), ...); keys carry their units
SERIES = {
    "PLANT_MEASUREMENTS": (("module_temp_c", "ModuleTemp", 1.0), ("inlet_temp_c", "InletAirTemp", 1.0),
                           ("current_a", "CellCurrent", 1.0)),
    "PLANT_STATUS": (("fan_applied_mps", "FanVelocityApplied", 1.0), ("safe_fan", "SafeFanActive", 1.0),
                     ("cmd_timeout", "CmdTimeoutActive", 1.0)),
    "ECU_FAN_COMMAND": (("fan_cmd_mps", "FanVelocityCmd", 1.0), ("mode", "ControllerMode", 1.0)),
    "ECU_STATUS": (("turnaround_ms", "TurnaroundTime", 1e-3), ("solver_status", "SolverStatus", 1.0),
                   ("fallback", "FallbackActive", 1.0), ("meas_timeout", "MeasTimeoutActive", 1.0),
                   ("iterations", "SolverIterations", 1.0)),
    "ECU_DIAG": (("round_trip_ms", "RoundTripTime", 1e-3), ("ecu_overruns", "EcuOverruns", 1.0),
                 ("meas_rejects", "MeasRejectCount", 1.0)),
    "PLANT_DIAG": (("plant_overruns", "PlantOverruns", 1.0), ("cmd_rejects", "CmdRejectCount", 1.0),
                   ("jitter_ms", "StepJitterMax", 1.0)),
}


def _nice_factor(k: float) -> float:
    """A measured speed-up rounded to two significant digits (9.97 -> 10): the monitor's timeouts."""
    return float(f"{k:.2g}") if k > 0 and math.isfinite(k) else 1.0


class ViewState(can.Listener):
    """What the view knows of the bus: receiver checks, latest values, bounded ring buffers.

    Fed from one thread (the bus reader or a log replay), read by the browser sessions; all
    under one lock.  Without ``realtime_factor`` the first frames wait until PLANT_STATUS has
    shown how fast plant time runs against bus time (the receiver's timeouts depend on it)."""

    #: frames held while the real-time factor is measured (~1 s of a 10x rig)
    PROBE_FRAMES = 600

    def __init__(self, realtime_factor: float | None = None, *, source: str = "", db=None,
                 ring: int = RING_POINTS, sample_s: float | None = None):
        self.db = db if db is not None else load_database()
        self.source = source
        # the ECU sends its frames once per controller sample (the DBC's 1 s is the PHEV default)
        self._cycle_times_s = {n: sample_s for n in message_names(sender="ECU", db=self.db)} if sample_s else None
        self._lock = threading.Lock()
        self._ring = {m: collections.deque(maxlen=ring) for m in SERIES}
        self._total = dict.fromkeys(SERIES, 0)          # points ever appended, per message
        self._latest: dict[str, dict] = {}
        self._status_id = self.db.get_message_by_name("PLANT_STATUS").frame_id
        self._probe: list[can.Message] = []
        self.monitor: MessageMonitor | None = None
        self.realtime_factor: float | None = None
        self.frames = 0
        self.timeouts = collections.Counter()           # re-inits after a timeout, per message
        self.last_bus_s: float | None = None
        self.last_wall_s: float | None = None           # time.time() when the last frame was fed
        self.finished = ""                              # why the source ended ("" while running)
        self._anchor: tuple[float, float] | None = None  # (bus s, PlantTime s) of the last PLANT_STATUS
        if realtime_factor is not None:
            self._start_monitor(realtime_factor)

    def _start_monitor(self, realtime_factor: float) -> None:
        self.realtime_factor = float(realtime_factor)
        self.monitor = MessageMonitor(None, self.db, realtime_factor=self.realtime_factor,
                                      cycle_times_s=self._cycle_times_s)

    def _measure_factor(self) -> float | None:
        pts = []
        for m in self._probe:
            if m.arbitration_id == self._status_id and not m.is_extended_id and len(m.data) == 8:
                pts.append((m.timestamp, self.db.decode_message(self._status_id, m.data)["PlantTime"]))
        if len(pts) < 2 or pts[-1][1] - pts[0][1] < 1.0:
            return None
        (b0, p0), (b1, p1) = pts[0], pts[-1]
        return _nice_factor((p1 - p0) / (b1 - b0)) if b1 > b0 else None

    # -- feeding (the bus's thread)
    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            if self.monitor is None:
                self._probe.append(msg)
                k = self._measure_factor()
                if k is None and len(self._probe) < self.PROBE_FRAMES:
                    return
                self._start_monitor(k or 1.0)
                probe, self._probe = self._probe, []
                for m in probe:
                    self._feed(m)
                return
            self._feed(msg)

    def flush(self, why: str) -> None:
        """The source ended: decode what the real-time probe still holds, say why."""
        with self._lock:
            if self.monitor is None:
                self._start_monitor(self._measure_factor() or 1.0)
                probe, self._probe = self._probe, []
                for m in probe:
                    self._feed(m)
            self.finished = why

    def _feed(self, msg: can.Message) -> None:
        self.frames += 1
        t = float(msg.timestamp)
        self.last_bus_s, self.last_wall_s = t, time.time()
        res = self.monitor.check_message(msg)
        if not res.accepted:
            return
        name, values = res.message, res.values
        self._latest[name] = values
        if name == "PLANT_STATUS":
            self._anchor = (t, float(values["PlantTime"]))
        if name not in SERIES:
            return
        x = self._plant_time(t)
        if x is None:
            return
        self._ring[name].append((x,) + tuple(float(values[sig]) * scale for _, sig, scale in SERIES[name]))
        self._total[name] += 1

    def _plant_time(self, bus_s: float) -> float | None:
        if self._anchor is None:
            return None
        return self._anchor[1] + (bus_s - self._anchor[0]) * self.realtime_factor

    # -- reading (the browser sessions)
    def new_points(self, seen: dict[str, int], max_points: int = MAX_PUSH_POINTS) -> dict[str, dict]:
        """Per message, the points appended since ``seen`` (updated in place) as columns,
        decimated to at most ``max_points``; the newest point is always included."""
        out = {}
        with self._lock:
            for name, ring in self._ring.items():
                n_new = min(self._total[name] - seen.get(name, 0), len(ring))
                seen[name] = self._total[name]
                if n_new <= 0:
                    continue
                rows = [ring[i] for i in range(len(ring) - n_new, len(ring))]    # from the end: no full copy
                if len(rows) > max_points:
                    step = math.ceil(len(rows) / max_points)
                    rows = rows[-1::-step][::-1]
                cols = list(zip(*rows))
                out[name] = {"time_s": list(cols[0])} | {
                    key: list(cols[i + 1]) for i, (key, _, _) in enumerate(SERIES[name])}
        return out

    def latest(self, message: str) -> dict | None:
        with self._lock:
            v = self._latest.get(message)
            return None if v is None else dict(v)

    def plant_time_s(self) -> float | None:
        with self._lock:
            return None if self.last_bus_s is None else self._plant_time(self.last_bus_s)

    def e2e_rows(self) -> list[dict]:
        """Per message: receive state now, accepted, lost, repeated, rejects by reason, timeouts."""
        with self._lock:
            mon, now = self.monitor, self.last_bus_s
            if mon is None or now is None:
                return []
            for ev in mon.drain_events():
                if ev.event == "reinit":
                    self.timeouts[ev.message] += 1
            rows = []
            for name in mon.message_names:
                c = mon.counts(name)
                state = mon.state(name, now).value
                rows.append({"message": name, "state": state, "accepted": sum(c[k] for k in
                             ("ok", "ok_some_lost", "initial", "resync")), "lost": c["lost"],
                             "repeated": c["repeated"], "rejects": mon.rejects(name),
                             "timeouts": self.timeouts[name] + (state == "TIMEOUT")})
            return rows


# ------------------------------------------------------------------ sources

class LogReplay:
    """Feeds a bus log to a :class:`ViewState` at ``speed`` times the pace it was recorded at."""

    def __init__(self, path: Path, state: ViewState, speed: float = 1.0):
        self.path, self.state, self.speed = path, state, float(speed)
        self.behind_max_s = 0.0           # worst lateness of a frame against its replay schedule
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="btms-view-replay", daemon=True)

    def start(self) -> "LogReplay":
        self._thread.start()
        return self

    def _run(self) -> None:
        t0 = w0 = None
        n = 0
        try:
            for msg in can.LogReader(str(self.path)):
                if self._stop.is_set():
                    break
                if t0 is None:
                    t0, w0 = msg.timestamp, time.monotonic()
                due = w0 + (msg.timestamp - t0) / self.speed
                ahead = due - time.monotonic()
                if ahead > 0.002:
                    if self._stop.wait(ahead):
                        break
                else:
                    self.behind_max_s = max(self.behind_max_s, -ahead)
                self.state.on_message_received(msg)
                n += 1
        except ValueError as exc:     # python-can's readers on a line or block they cannot parse
            self.state.flush(f"replay stopped: {self.path.name} unreadable after {n} frames ({exc})")
            return
        self.state.flush(f"replay of {self.path.name} finished: {n} frames")

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)


class LiveBus:
    """One more receiver on the rig's bus (every ID, sends nothing), read in batches."""

    def __init__(self, rig, state: ViewState):
        from dbc.bus import open_bus
        from dbc.node_runtime import PollingReader

        self.bus = open_bus(rig)
        self.reader = PollingReader(self.bus, [state], READER_POLL_S)

    def stop(self) -> None:
        self.reader.stop()
        self.bus.shutdown()


# ------------------------------------------------------------------ the page

def _require_bokeh() -> None:
    try:
        import bokeh  # noqa: F401
    except ImportError:
        raise ConfigError("btms view: needs Bokeh (allowed: pip install 'btms-hil[view]')") from None


_LAMP = ('<span class="lamp" style="display:inline-block;margin:0 10px 0 0;padding:2px 8px;border-radius:3px;'
         'font:12px monospace;background:{bg};color:{fg}" id="{id}" data-value="{v}">{label}</span>')


def _lamp(ident: str, label: str, on: bool | None) -> str:
    bg, fg = ("#c62828", "#fff") if on else (("#2e7d32", "#fff") if on is not None else ("#bbb", "#333"))
    return _LAMP.format(bg=bg, fg=fg, id=ident, v="" if on is None else int(on), label=label)


def _tile(ident: str, label: str, value: str, unit: str, alarm: bool = False, data: str = "") -> str:
    color = "#c62828" if alarm else "#111"
    return (f'<div style="display:inline-block;min-width:118px;margin:0 8px 6px 0;padding:6px 10px;'
            f'border:1px solid #ccc;border-radius:4px;background:#fafafa;font-family:monospace">'
            f'<div style="font-size:11px;color:#555">{label}</div>'
            f'<div style="font-size:22px;color:{color}"><span id="{ident}"{data}>{value}</span>'
            f'<span style="font-size:12px;color:#555"> {unit}</span></div></div>')


def _fmt(v, digits: int) -> str:
    return "--" if v is None else f"{v:.{digits}f}"


def build_document(doc, state: ViewState, title: str = "", xcp=None) -> None:
    """One browser session: the plots, the status tiles, the E2E table, a 5 Hz refresh; with
    ``xcp`` (a :class:`btms_hil.xcp_panel.XcpPanel`) the ECU's XCP measurements and a control
    that writes the thermostat's on-temperature through XCP."""
    from bokeh.layouts import column, row
    from bokeh.models import ColumnDataSource, Div, Span
    from bokeh.plotting import figure

    srcs = {m: ColumnDataSource({"time_s": []} | {k: [] for k, _, _ in cols}) for m, cols in SERIES.items()}
    common = dict(height=210, sizing_mode="stretch_width", tools="xpan,xwheel_zoom,box_zoom,reset,save",
                  active_scroll="xwheel_zoom", x_axis_label="plant time (s)")
    p_temp = figure(title="Module temperature against the limit", y_axis_label="°C", **common)
    xr = p_temp.x_range
    p_temp.line("time_s", "module_temp_c", source=srcs["PLANT_MEASUREMENTS"], color="#c62828", width=2,
                legend_label="ModuleTemp")
    p_temp.line("time_s", "inlet_temp_c", source=srcs["PLANT_MEASUREMENTS"], color="#1565c0", width=1.5,
                legend_label="InletAirTemp")
    p_temp.add_layout(Span(location=TEMP_LIMIT_C, dimension="width", line_color="#c62828", line_dash="dashed",
                           line_width=1))
    p_temp.line([], [], color="#c62828", line_dash="dashed", legend_label=f"limit {TEMP_LIMIT_C:g} °C")
    p_cur = figure(title="Cell current", y_axis_label="A", x_range=xr, **common)
    p_cur.line("time_s", "current_a", source=srcs["PLANT_MEASUREMENTS"], color="#6a1b9a", width=1,
               legend_label="CellCurrent")
    p_fan = figure(title="Fan: command vs applied", y_axis_label="m/s", x_range=xr, **common)
    p_fan.line("time_s", "fan_applied_mps", source=srcs["PLANT_STATUS"], color="#2e7d32", width=2.5,
               legend_label="FanVelocityApplied (plant)")
    p_fan.step("time_s", "fan_cmd_mps", source=srcs["ECU_FAN_COMMAND"], mode="after", color="#ef6c00", width=1.5,
               line_dash="dashed", legend_label="FanVelocityCmd (ECU)")     # on top: seen where they agree
    p_time = figure(title="ECU turnaround and round trip", y_axis_label="ms", x_range=xr, **common)
    p_time.scatter("time_s", "turnaround_ms", source=srcs["ECU_STATUS"], size=3, color="#00838f",
                   legend_label="TurnaroundTime")
    p_time.scatter("time_s", "round_trip_ms", source=srcs["ECU_DIAG"], size=3, color="#8d6e63", marker="triangle",
                   legend_label="RoundTripTime")
    p_over = figure(title="Overruns (counters since start)", y_axis_label="steps", x_range=xr, **common)
    p_over.step("time_s", "plant_overruns", source=srcs["PLANT_DIAG"], mode="after", color="#ad1457", width=2,
                legend_label="PlantOverruns")
    p_over.step("time_s", "ecu_overruns", source=srcs["ECU_DIAG"], mode="after", color="#283593", width=2,
                legend_label="EcuOverruns")
    for p in (p_temp, p_cur, p_fan, p_time, p_over):
        p.legend.location = "top_left"
        p.legend.background_fill_alpha = 0.6
        p.legend.label_text_font_size = "9pt"
        p.toolbar.logo = None
        p.title.text_font_size = "11pt"

    head = Div(text="", sizing_mode="stretch_width")
    tiles = Div(text="", sizing_mode="stretch_width")
    lamps = Div(text="", sizing_mode="stretch_width")
    e2e = Div(text="", width=560)
    modes = state.db.get_message_by_name("ECU_FAN_COMMAND").get_signal_by_name("ControllerMode").choices or {}
    solver = state.db.get_message_by_name("ECU_STATUS").get_signal_by_name("SolverStatus").choices or {}
    seen: dict[str, int] = {}
    tick = {"n": 0, "wall": time.monotonic()}

    def refresh() -> None:
        for name, cols in state.new_points(seen).items():
            srcs[name].stream(cols, rollover=RING_POINTS)
        tick["n"] += 1
        meas, st, cmd = state.latest("PLANT_MEASUREMENTS"), state.latest("PLANT_STATUS"), \
            state.latest("ECU_FAN_COMMAND")
        ecu, ediag, pdiag = state.latest("ECU_STATUS"), state.latest("ECU_DIAG"), state.latest("PLANT_DIAG")
        temp = meas and meas["ModuleTemp"]
        pt = state.plant_time_s()
        lag = None if state.last_wall_s is None or state.finished else time.time() - state.last_wall_s
        head.text = (f'<div style="font:13px monospace;padding:4px 0;border-bottom:2px solid #333">'
                     f'<b style="font-size:15px">btms view</b> &nbsp; {title or state.source} &nbsp;|&nbsp; '
                     f'plant time <span id="plant-time-s">{_fmt(pt, 1)}</span> s &nbsp;|&nbsp; '
                     f'real-time factor {_fmt(state.realtime_factor, 3 if (state.realtime_factor or 1) < 1 else 0)}'
                     f' &nbsp;|&nbsp; frames <span id="frames">{state.frames}</span> &nbsp;|&nbsp; '
                     f'page refresh #<span id="refresh-count">{tick["n"]}</span> '
                     f'({1000 * UPDATE_S:.0f} ms) &nbsp;|&nbsp; last frame '
                     f'{"--" if lag is None else f"{lag * 1000:.0f} ms ago"}'
                     f'{" &nbsp;|&nbsp; <b>" + state.finished + "</b>" if state.finished else ""}</div>')
        mode = modes.get(cmd["ControllerMode"], cmd["ControllerMode"]) if cmd else None
        tiles.text = "".join((
            _tile("module-temp-c", "ModuleTemp", _fmt(temp, 2), "°C", alarm=bool(temp and temp > TEMP_LIMIT_C),
                  data=f' data-plant-time-s="{_fmt(pt, 3)}"'),
            _tile("inlet-temp-c", "InletAirTemp", _fmt(meas and meas["InletAirTemp"], 2), "°C"),
            _tile("current-a", "CellCurrent", _fmt(meas and meas["CellCurrent"], 2), "A"),
            _tile("fan-cmd-mps", "FanVelocityCmd", _fmt(cmd and cmd["FanVelocityCmd"], 2), "m/s"),
            _tile("fan-applied-mps", "FanVelocityApplied", _fmt(st and st["FanVelocityApplied"], 2), "m/s"),
            _tile("controller-mode", "ControllerMode", str(mode or "--"), "", alarm=mode == "FALLBACK"),
            _tile("turnaround-ms", "TurnaroundTime", _fmt(ecu and ecu["TurnaroundTime"] / 1000, 2), "ms"),
            _tile("plant-overruns", "PlantOverruns", str(pdiag["PlantOverruns"]) if pdiag else "--", ""),
            _tile("ecu-overruns", "EcuOverruns", str(ediag["EcuOverruns"]) if ediag else "--", "")))
        lamps.text = '<div style="padding:2px 0 6px 0">' + "".join((
            _lamp("fallback-active", "FallbackActive", ecu and bool(ecu["FallbackActive"])),
            _lamp("meas-timeout-active", "MeasTimeoutActive (degraded)", ecu and bool(ecu["MeasTimeoutActive"])),
            _lamp("safe-fan-active", "SafeFanActive", st and bool(st["SafeFanActive"])),
            _lamp("cmd-timeout-active", "CmdTimeoutActive", st and bool(st["CmdTimeoutActive"])),
            _lamp("solver-status", f"Solver {solver.get(ecu['SolverStatus'], '--') if ecu else '--'}",
                  ecu and ecu["SolverStatus"] not in (0, 1)),
            _lamp("over-limit", f"ModuleTemp > {TEMP_LIMIT_C:g} °C", temp and temp > TEMP_LIMIT_C))) + "</div>"
        e2e.text = _e2e_table(state.e2e_rows())
        if xcp is not None:
            xcp_refresh()

    xcp_row, xcp_refresh = _xcp_widgets(xcp) if xcp is not None else (None, None)
    doc.title = "btms view"
    doc.add_root(column(head, tiles, lamps, *([xcp_row] if xcp_row is not None else []),
                        row(column(p_temp, p_fan, p_over, sizing_mode="stretch_width"),
                            column(Div(text='<div style="font:bold 11pt sans-serif;padding:4px 0">'
                                            'Receiver checks (E2E profile 1) per message</div>'), e2e,
                                   p_cur, p_time, sizing_mode="stretch_width"),
                            sizing_mode="stretch_width"),
                        sizing_mode="stretch_width"))
    refresh()
    doc.add_periodic_callback(refresh, int(UPDATE_S * 1000))


#: the calibration the page offers (an A2L CHARACTERISTIC of ecu_ctrl.xcp_slave)
XCP_CAL = "thermostat_on_temp_c"


def _xcp_widgets(xcp):
    """(the XCP row, its refresh): measurement tiles, a spinner within the A2L limits and a
    button that writes it through XCP (the ECU applies it at its next sample or refuses it)."""
    from bokeh.layouts import row
    from bokeh.models import Button, Div, Spinner

    cal = xcp.cals[XCP_CAL]
    tiles = Div(text="", sizing_mode="stretch_width")
    spin = Spinner(title=f"{XCP_CAL} ({cal.unit}, {cal.lower:g}..{cal.upper:g})", low=cal.lower, high=cal.upper,
                   step=0.5, value=None, width=230, name="xcp-cal-value")
    button = Button(label="write via XCP", button_type="primary", width=140, name="xcp-write")
    status = Div(text="", width=520)

    def write() -> None:
        if spin.value is not None:
            xcp.write(XCP_CAL, float(spin.value))
            refresh()

    def refresh() -> None:
        m = xcp.latest
        if spin.value is None and XCP_CAL in m:
            spin.value = round(m[XCP_CAL], 2)
        tiles.text = "".join((
            _tile("xcp-cost", "XCP cost", _fmt(m.get("cost"), 3), ""),
            _tile("xcp-iterations", "XCP iterations", str(m["iterations"]) if "iterations" in m else "--", ""),
            _tile("xcp-turnaround-ms", "XCP turnaround", _fmt(m["turnaround_s"] * 1000 if "turnaround_s" in m
                                                           else None, 2), "ms"),
            _tile("xcp-cal", XCP_CAL, _fmt(m.get(XCP_CAL), 2), cal.unit)))
        status.text = (f'<div style="font:12px monospace;padding-top:18px">XCP: {xcp.status}<br>last write: '
                       f'<span id="xcp-status">{xcp.verdict or "--"}</span></div>')

    button.on_click(write)
    return row(tiles, spin, button, status, sizing_mode="stretch_width"), refresh


def _e2e_table(rows: list[dict]) -> str:
    th = "".join(f'<th style="padding:1px 6px;text-align:right">{h}</th>'
                 for h in ("state", "accepted", "lost", "repeated", "rejects", "timeouts"))
    out = [f'<table id="e2e" style="font:11px monospace;border-collapse:collapse"><tr>'
           f'<th style="text-align:left">message</th>{th}</tr>']
    for r in rows:
        rej = sum(r["rejects"].values())
        why = ", ".join(f"{k} {v}" for k, v in r["rejects"].items() if v)
        bg = {"VALID": "#e8f5e9", "NODATA": "#eee"}.get(r["state"], "#ffebee")
        bad = "color:#c62828;font-weight:bold" if rej or r["timeouts"] else ""
        out.append(f'<tr data-message="{r["message"]}" style="border-top:1px solid #ddd">'
                   f'<td>{r["message"]}</td><td style="background:{bg};text-align:right">{r["state"]}</td>'
                   f'<td style="text-align:right">{r["accepted"]}</td><td style="text-align:right">{r["lost"]}</td>'
                   f'<td style="text-align:right">{r["repeated"]}</td>'
                   f'<td style="text-align:right;{bad}" title="{why}" class="rejects">{rej}</td>'
                   f'<td style="text-align:right;{bad}" class="timeouts">{r["timeouts"]}</td></tr>')
    return "".join(out) + "</table>"


class ViewServer:
    """The Bokeh server on 127.0.0.1, on its own tornado loop in a daemon thread."""

    def __init__(self, state: ViewState, *, port: int = DEFAULT_PORT, title: str = "",
                 sock: socket.socket | None = None, xcp=None):
        _require_bokeh()
        self.state, self.title, self._port, self._sock, self.xcp = state, title, port, sock, xcp
        self.port: int | None = None
        self.sources: list = []           # stopped by close() (LiveBus, LogReplay)
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._loop = None
        self._thread = threading.Thread(target=self._run, name="btms-view-http", daemon=True)

    @property
    def url(self) -> str:
        return f"http://{VIEW_HOST}:{self.port}/"

    def start(self) -> "ViewServer":
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None:
            raise self._error
        return self

    def _sockets(self) -> list[socket.socket]:
        if self._sock is not None:          # bound by the parent (--netns-pid): tornado accepts non-blocking
            self._sock.setblocking(False)
            return [self._sock]
        from tornado.netutil import bind_sockets

        try:
            return bind_sockets(self._port, VIEW_HOST, family=socket.AF_INET)
        except OSError as exc:
            raise ConfigError(f"view: {VIEW_HOST}:{self._port} cannot listen ({exc.strerror}) "
                              f"(allowed: a free port: btms view --port N, 0 = any)") from None

    def _run(self) -> None:
        import asyncio

        from bokeh.application import Application
        from bokeh.application.handlers.function import FunctionHandler
        from bokeh.server.server import BaseServer
        from bokeh.server.tornado import BokehTornado
        from tornado.httpserver import HTTPServer
        from tornado.ioloop import IOLoop

        try:
            asyncio.set_event_loop(asyncio.new_event_loop())
            sockets = self._sockets()
            self.port = sockets[0].getsockname()[1]
            app = BokehTornado({"/": Application(FunctionHandler(
                lambda doc: build_document(doc, self.state, self.title, self.xcp)))},
                extra_websocket_origins=[f"{VIEW_HOST}:{self.port}", f"localhost:{self.port}"])
            http = HTTPServer(app)
            http.add_sockets(sockets)
            self._loop = IOLoop.current()
            server = BaseServer(self._loop, app, http)
            server.start()
        except BaseException as exc:  # noqa: BLE001 - handed to start(), which raises it in the caller
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        self._loop.start()
        server.stop()

    def close(self) -> None:
        for src in self.sources:
            src.stop()
        if self._loop is not None:
            self._loop.add_callback(self._loop.stop)
            self._thread.join(5.0)


# ------------------------------------------------------------------ entry points

def attach_rig(scn, *, in_process: bool = False, netns: bool = False, port: int = DEFAULT_PORT,
               xcp: bool = False) -> ViewServer:
    """``btms hil --view``: the view as one more receiver on the scenario's bus (the in-process
    rig's ``virtual`` channel), served while the run goes on; returns the running server.
    ``xcp``: also an XCP master on a bus of its own (:func:`xcp_panel`)."""
    _require_bokeh()
    if netns:       # inside the namespace its 127.0.0.1 is not the host's
        raise ConfigError("--view: a --netns rig's page would be served inside its namespace (allowed: --view "
                          "with --in-process or socketcan; for --netns: btms view --netns-pid PID)")
    rig = replace(scn.rig, interface="virtual") if in_process else scn.rig
    state = ViewState(rig.realtime_factor, source=f"live {rig.interface}:{rig.channel} ({scn.name})",
                      sample_s=scn.command_period_s)
    live = LiveBus(rig, state)
    panel = xcp_panel(rig) if xcp else None
    try:
        server = ViewServer(state, port=port, xcp=panel).start()
    except ConfigError:          # the port is taken (another run's view): any free one, the URL says which
        server = ViewServer(state, port=0, xcp=panel).start()
    server.sources += [live] + ([panel] if panel else [])
    print(f"btms view: {server.url} (live while the run goes on)", file=sys.stderr)
    return server


def xcp_panel(rig):
    """The page's XCP master on its own bus (it sends on XCP_ECU_CMD), polling; the DBC must
    declare the XCP frames."""
    from dbc.bus import open_bus
    from dbc.database import transport_frames
    from ecu_ctrl.uds_server import XCP_CMD, XCP_RES

    from .xcp_panel import XcpPanel

    if not {XCP_CMD, XCP_RES} <= set(transport_frames()):
        raise ConfigError(f"--xcp: the DBC declares no {XCP_CMD}/{XCP_RES} (allowed: --xcp with the rig's DBC)")
    res_id = transport_frames()[XCP_RES].frame_id       # its bus receives only the slave's answers
    return XcpPanel(open_bus(rig, can_filters=[{"can_id": res_id, "can_mask": 0x7FF, "extended": False}])).start()


def _netns_reexec(pid: int, argv: list[str], port: int) -> int:
    """Bind the page's socket here (the host's loopback), then run this view inside the rig's
    namespace (nsenter, as docs/tools.md joins it) with that socket handed down: the bus is the
    namespace's, the page the host's."""
    import shutil
    import subprocess

    if not shutil.which("nsenter"):
        raise RigError("--netns-pid: nsenter (util-linux) is not installed")
    if not Path(f"/proc/{pid}/ns/net").exists():
        raise ConfigError(f"--netns-pid: {pid}: no such process (allowed: the pid of a process of the "
                          f"running `btms hil --netns`, e.g. $(pgrep -n -f plant_sim.node))")
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((VIEW_HOST, port))
    except OSError as exc:
        raise ConfigError(f"--port: {VIEW_HOST}:{port} cannot be used ({exc.strerror})") from None
    sock.listen(128)
    rest, skip = [], False
    for a in argv:
        if skip or a.startswith("--netns-pid"):
            skip = a == "--netns-pid" and not skip
            continue
        rest.append(a)
    cmd = ["nsenter", "--target", str(pid), "--user", "--net", "--preserve-credentials", "--",
           sys.executable, "-m", "btms_hil.view", *rest, "--interface", "udp_multicast", "--channel", UDP_GROUP,
           "--http-fd", str(sock.fileno())]
    print(f"btms view: http://{VIEW_HOST}:{sock.getsockname()[1]}/ (bus inside the namespace of pid {pid})",
          file=sys.stderr)
    try:
        return subprocess.call(cmd, pass_fds=(sock.fileno(),))
    except KeyboardInterrupt:
        return 130


def main(argv=None, prog: str = "btms view") -> int:
    ap = ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    ap.add_argument("log", nargs="?", help="a bus log to replay (.log .asc .blf .trc .mf4); without it: "
                                           "attach to the live bus")
    ap.add_argument("--speed", type=float, default=1.0, help="replay: times the recorded pace (default 1)")
    ap.add_argument("--scenario", help="the scenario's rig (live: its bus) and its real-time factor and sample time")
    ap.add_argument("--interface", help="live: python-can interface (default socketcan, or the scenario's)")
    ap.add_argument("--channel", help="live: channel (default vcan0, or the scenario's)")
    ap.add_argument("--netns-pid", type=int, metavar="PID",
                    help="live: the udp_multicast bus inside a running `btms hil --netns` (PID: any of its "
                         "processes); the page stays on this host's 127.0.0.1")
    ap.add_argument("--realtime-factor", type=float, metavar="K",
                    help="the rig's speed-up for the receiver's timeouts (default: measured from PlantTime)")
    ap.add_argument("--sample-s", type=float, metavar="S",
                    help="the controller's sample time, the ECU frames' period (default: the scenario's, else the "
                         "DBC's 1 s)")
    ap.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port on {VIEW_HOST} (default {DEFAULT_PORT})")
    ap.add_argument("--xcp", action="store_true", help="live: also measure and calibrate the ECU through XCP "
                                                       "(the page sends on XCP_ECU_CMD)")
    ap.add_argument("--http-fd", type=int, help=argparse.SUPPRESS)
    argv = list(sys.argv[1:] if argv is None else argv)
    args = ap.parse_args(argv)
    live = None
    try:
        _require_bokeh()
        if args.realtime_factor is not None and not (math.isfinite(args.realtime_factor)
                                                     and args.realtime_factor > 0):
            raise ConfigError(f"--realtime-factor: {args.realtime_factor!r} (allowed: a number > 0)")
        if args.sample_s is not None and not (math.isfinite(args.sample_s) and args.sample_s > 0):
            raise ConfigError(f"--sample-s: {args.sample_s!r} (allowed: a number of seconds > 0)")
        if not 0 <= args.port <= 65535:
            raise ConfigError(f"--port: {args.port} (allowed: 0..65535, 0 = any free port)")
        if args.log:
            from dbc.buslog import bus_log_problem

            if args.xcp:
                raise ConfigError("--xcp: a replay has no ECU to talk to (allowed: --xcp on a live bus)")
            if args.netns_pid or args.interface or args.channel:
                raise ConfigError("LOG: a replay reads no bus (allowed: LOG, or --interface/--channel/--netns-pid "
                                  "for a live bus)")
            if not (math.isfinite(args.speed) and args.speed > 0):
                raise ConfigError(f"--speed: {args.speed!r} (allowed: a number > 0, 1 = as recorded)")
            problem = bus_log_problem(args.log)
            if problem:
                raise ConfigError(f"{args.log}: {problem}")
            if not Path(args.log).is_file():
                raise ConfigError(f"{args.log}: no such bus log")
        elif args.netns_pid:
            if args.interface or args.channel or args.scenario:
                raise ConfigError("--netns-pid: the bus is the namespace's udp_multicast group "
                                  "(allowed: without --interface/--channel/--scenario)")
            return _netns_reexec(args.netns_pid, argv, args.port)
        sock = socket.socket(fileno=args.http_fd) if args.http_fd is not None else None
        if args.log:
            scn = _scenario(args)
            state = ViewState(args.realtime_factor or (scn.rig.realtime_factor if scn else None),
                              source=f"replay {args.log} at {args.speed:g}x",
                              sample_s=args.sample_s or (scn.command_period_s if scn else None))
            server = ViewServer(state, port=args.port, sock=sock).start()
            print(f"btms view: {server.url} (replaying {args.log} at {args.speed:g}x; Ctrl-C stops)",
                  file=sys.stderr)
            replay = LogReplay(Path(args.log), state, args.speed).start()
            replay.join()
            print(f"btms view: {state.finished}; the page stays up until Ctrl-C", file=sys.stderr)
        else:
            scn, rig = _live_rig(args)
            state = ViewState(args.realtime_factor or (rig.realtime_factor if scn else None),
                              source=f"live {rig.interface}:{rig.channel}", sample_s=args.sample_s or
                              (scn.command_period_s if scn else None))
            live = LiveBus(rig, state)
            panel = xcp_panel(rig) if args.xcp else None
            server = ViewServer(state, port=args.port, sock=sock, xcp=panel).start()
            print(f"btms view: {server.url} (live {rig.interface}:{rig.channel}; Ctrl-C stops)", file=sys.stderr)
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        return 0
    except (ConfigError, RigError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    finally:
        if live is not None:
            live.stop()


def _scenario(args):
    """The --scenario (its rig, real-time factor and sample time), validated, or None."""
    from .scenario import load_scenario

    return load_scenario(args.scenario) if args.scenario else None


def _live_rig(args):
    from btms_schema.scenario import RigConfig

    from .netns import inside

    scn = _scenario(args)
    rig = scn.rig if scn else RigConfig()
    if inside() and not (args.interface or args.channel or args.scenario):
        rig = replace(rig, interface="udp_multicast", channel=UDP_GROUP)
    if args.interface:
        rig = replace(rig, interface=args.interface)
    if args.channel:
        rig = replace(rig, channel=args.channel)
    rig.check()
    return scn, rig


if __name__ == "__main__":
    sys.exit(main(prog=f"btms view (pid {os.getpid()})"))
