"""HIL launcher and report: plant and ECU on the scenario's CAN bus, then MIL vs HIL.

    btms hil SCENARIO --out runs/X               # two OS processes on the scenario's bus (SocketCAN)
    btms hil SCENARIO --out runs/X --in-process  # two threads on python-can's virtual bus

The one launcher (``launch_scripts/run-hil`` is a thin call of it, inside the VM too):

1. validate the whole scenario (every section, by its owner) and the bus, before any file;
2. write ``trip_prediction.csv`` -- the trip's load profile computed here with plant_sim,
   handed to the ECU as a file (like a navigation unit; the ECU never imports plant_sim);
3. record the bus (this process's own bus connection, python-can's ``can.Logger`` -> candump
   ``bus.log``), start the ECU (``btms ecu``), wait until it is on the bus (its first
   ECU_STATUS), then the plant (``btms plant``); both read the command period from the
   scenario (``rig.command_period_s``);
4. wait for the plant to reach the end of the cycle, SIGINT the ECU, collect ``plant.csv`` /
   ``ecu.csv`` and their summaries;
5. run the SAME scenario model-in-the-loop (``mil/``: the same ECU application) and write the
   report: ``report.md``, ``summary.txt``, ``mil_vs_hil.png``, ``timing.png``,
   ``hil_timeseries.csv`` (the HIL run on the controller's sample grid) and ``hil.json``.

The run folder is marked ``INCOMPLETE`` until the report is written (an interrupted or
failed run keeps the marker, with the reason); an existing folder is not overwritten without
``--force``.  The launchers are btms_hil.launch (one supervision loop, a thread or a process
per node); the records, comparison, verdict and plots btms_hil.report.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from btms_schema import BtmsError, ConfigError, RigError
from btms_schema.paths import outside_run_folder
from dbc.bus import UDP_GROUP, open_bus
from dbc.buslog import formats_help
from dbc.node_runtime import EXIT_USAGE, ArgumentParser, add_rt_priority, node_cpus, write_json

from .launch import NodeFailed, ecu_priority, node_scenario_file, run_in_process, run_processes
from .mil import run_mil
from .perturb import refuse_outside_mil
from .report import read_csv, write_report
from .runfolder import RunFolder, default_run_dir
from .scenario import Scenario, load_scenario
from .validity import EXIT_INVALID

__all__ = ["HilResult", "NodeFailed", "UDP_GROUP", "main", "node_scenario_file", "read_csv", "record_hil",
           "report_hil", "run_hil", "trip_prediction"]


def trip_prediction(scn: Scenario, out_dir: Path) -> Path:
    """Write the trip's load profile for the ECU's perfect preview (the navigation unit's job)."""
    from plant_sim.plant import build_plant

    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "trip_prediction.csv"
    build_plant(scn.plant, scn.drive_cycle(), scn.base_dir).trip_profile.to_csv(path)
    return path


# ------------------------------------------------------------------ CLI

@dataclass
class HilResult:
    out: Path
    report: dict = field(default_factory=dict)


def record_hil(scn: Scenario, out: Path, *, in_process: bool = False, progress: bool = True,
               rt_priority: int = 0, pin_cpus: bool | None = None) -> dict:
    """Steps 2-4: the trip prediction, the two nodes and the bus log in ``out``."""
    refuse_outside_mil(scn, "the HIL rig")
    trip_csv = trip_prediction(scn, out)
    load0 = os.getloadavg()[0]
    if in_process:
        run = run_in_process(scn, out, trip_csv, progress=progress, rt_priority=rt_priority)
    else:
        run = run_processes(scn, out, trip_csv, progress=progress, rt_priority=rt_priority, pin_cpus=pin_cpus)
    run["rt_priority"] = (f"SCHED_FIFO {rt_priority} (plant), {ecu_priority(rt_priority)} (ECU)" if rt_priority
                          else "normal (SCHED_OTHER)")
    run["host_load"] = f"{load0:.1f} at start, {os.getloadavg()[0]:.1f} at end ({os.cpu_count()} CPUs)"
    write_json(out / "run.json", run)
    return run


def report_hil(scn: Scenario, out: Path, *, progress: bool = True) -> dict:
    """Step 5: MIL of the same scenario and the report, for a recorded run in ``out``."""
    run = json.loads((out / "run.json").read_text())
    mil_res = run_mil(scn, out / "mil", progress=progress)
    return write_report(scn, out, mil_res, run)


def run_hil(scn: Scenario, out: str | Path, *, in_process: bool = False, progress: bool = True,
            rt_priority: int = 0, force: bool = False, pin_cpus: bool | None = None) -> HilResult:
    """The whole HIL experiment for one scenario in a run folder; returns the report's numbers."""
    with RunFolder(Path(out), force=force) as folder:
        record_hil(scn, folder.path, in_process=in_process, progress=progress, rt_priority=rt_priority,
                   pin_cpus=pin_cpus)
        report = report_hil(scn, folder.path, progress=progress)
    return HilResult(folder.path, report)


def main(argv=None, prog: str = "btms hil") -> int:
    ap = ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    ap.add_argument("scenario", help="scenario YAML file or packaged name")
    ap.add_argument("--out", help="run folder (default runs/<time>_hil_<name>)")
    ap.add_argument("--force", action="store_true", help="replace an existing run folder")
    ap.add_argument("--in-process", action="store_true",
                    help="both nodes as threads on python-can's virtual bus (hosts without vcan0)")
    ap.add_argument("--netns", action="store_true",
                    help="no kernel CAN: plant and ECU as two OS processes on python-can's udp_multicast, inside a "
                         "private network namespace whose only interface is lo (btms_hil.netns)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--view", action="store_true", help="serve the live web view of the bus on 127.0.0.1 while the "
                                                        "run goes on (btms_hil.view; needs btms-hil[view])")
    ap.add_argument("--xcp", action="store_true", help="with --view: the page also measures and calibrates the ECU "
                                                       "through XCP (btms_hil.xcp_panel)")
    ap.add_argument("--bus-log", metavar="NAME", help=f"bus recording in the run folder, format by suffix: "
                                                      f"{formats_help()} (default rig.bus_log)")
    add_rt_priority(ap, "the plant loop (the ECU at N-1)")
    ap.add_argument("--pin-cpus", action=argparse.BooleanOptionalAction, default=None,
                    help="two processes: pin the plant and the ECU to a CPU each (the last two this launcher may "
                         "use; default: on when it may use two or more); unpinned, the kernel wakes the ECU for "
                         "the plant's frames on the plant's CPU, where it waits out the plant's step "
                         "(benchmarks/bench_netns.py --stages)")
    phase = ap.add_mutually_exclusive_group()
    phase.add_argument("--prepare", action="store_true",
                       help="validate, check the bus and write trip_prediction.csv (split machines: btms ecu "
                            "--trip-prediction)")
    phase.add_argument("--no-report", action="store_true",
                       help="record only (plant, ECU, bus log); --report-only writes the report later")
    phase.add_argument("--report-only", action="store_true",
                       help="run MIL and write the report for a run recorded with --no-report")
    argv = list(sys.argv[1:] if argv is None else argv)
    args = ap.parse_args(argv)
    out = None
    try:
        scn = load_scenario(args.scenario)
        refuse_outside_mil(scn, "btms hil")
        if args.bus_log:
            if outside_run_folder(args.bus_log):        # named as the option, not as the scenario's rig.bus_log
                raise ConfigError(f"--bus-log: {outside_run_folder(args.bus_log)}")
            scn = scn.replace(rig=dict(scn.mapping()["rig"], bus_log=args.bus_log))
        if args.pin_cpus:
            if args.in_process:
                raise ConfigError("--pin-cpus: pins two OS processes (allowed: without --in-process)")
            node_cpus()                              # fewer than two CPUs: say so now
        if args.view:                 # one more receiver on the rig's bus, a daemon thread (btms_hil.view)
            from .view import attach_rig

            attach_rig(scn, in_process=args.in_process, netns=args.netns, xcp=args.xcp)
        elif args.xcp:
            raise ConfigError("--xcp: the view's XCP panel (allowed: with --view)")
        if args.netns:
            if args.in_process:
                raise ConfigError("--netns: runs two OS processes (allowed: --netns or --in-process, not both)")
            from . import netns

            if not netns.inside():                   # the whole launcher once into the namespace
                why = netns.unavailable() or (args.rt_priority and netns.rt_priority_problem())
                if why:
                    raise RigError(f"--netns: {why}")
                return subprocess.call(netns.netns_argv([sys.executable, "-m", "btms_hil.cli", "hil", *argv]))
            # python-can's IPv4 group: loopback does not deliver IPv6 multicast; the namespace is this run's
            scn = scn.replace(rig=dict(scn.mapping()["rig"], interface="udp_multicast", channel=UDP_GROUP))
        out = Path(args.out) if args.out else default_run_dir("hil", scn.name)
        if not args.in_process and not args.report_only:
            open_bus(scn.rig).shutdown()          # a missing bus: one line now, before any file
        if args.prepare:
            out.mkdir(parents=True, exist_ok=True)
            print(trip_prediction(scn, out))
            return 0
        report = None
        if args.report_only:
            with RunFolder(out, resume=True) as folder:
                report = report_hil(scn, folder.path, progress=not args.quiet)
        elif args.no_report:
            with RunFolder(out, force=args.force, keep_marker=True) as folder:
                record_hil(scn, folder.path, in_process=args.in_process, progress=not args.quiet,
                           rt_priority=args.rt_priority, pin_cpus=args.pin_cpus)
        else:
            report = run_hil(scn, out, in_process=args.in_process, progress=not args.quiet,
                             rt_priority=args.rt_priority, force=args.force, pin_cpus=args.pin_cpus).report
        print(f"wrote {out}/" + ("" if args.no_report else "report.md"))
        if report is None:
            return 0
        print(f"{scn.name}: {report['validity']['verdict']}")        # the console's last line: the verdict
        return 0 if report["validity"]["valid"] else EXIT_INVALID
    except NodeFailed as exc:
        print(f"{prog}: {exc} (log: {out}/{exc.name}.log)", file=sys.stderr)
        return EXIT_USAGE if exc.rc == EXIT_USAGE else 1
    except BtmsError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; what was recorded so far is in {out} (marked INCOMPLETE)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main(prog="python -m btms_hil.hil"))
