"""``btms`` command line: MIL, HIL, the two rig processes, sweeps, identification, demo.

Every user error (bad scenario, missing bus) is one clear line on stderr and exit
status 2; an interrupted run (Ctrl-C) keeps what it wrote and exits 130.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from btms_schema import ConfigError


def _out_dir(args, scn_name: str, kind: str) -> Path:
    if args.out:
        return Path(args.out)
    import time

    return Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}_{kind}_{scn_name}"


def cmd_mil(args) -> int:
    from .mil import run_mil
    from .results import plot_runs, summary_table
    from .scenario import load_scenario

    records, summaries = [], []
    for path in args.scenario:
        scn = load_scenario(path)
        out = _out_dir(args, scn.name, "mil") if len(args.scenario) == 1 else \
            _out_dir(args, "compare", "mil") / scn.name
        res = run_mil(scn, out, progress=not args.quiet)
        records.append(res.record)
        summaries.append(res.summary)
    ev = scn.platform == "ev"
    top = Path(args.out) if args.out else out if len(args.scenario) == 1 else out.parent
    table = summary_table(summaries, ev=ev)
    (top / "summary.txt").write_text(table + "\n")
    png = plot_runs(records, top / "temperature_fan.png", title=", ".join(r.label for r in records), ev=ev)
    print(table)
    print(f"\nwrote {top}/ (timeseries.csv, summary.txt, {png.name})")
    return 0


def cmd_hil(args) -> int:
    from .hil import main as hil_main

    return hil_main(args.rest)


def cmd_plant(args) -> int:
    from plant_sim.node import main as node_main

    return node_main(args.rest)


def cmd_ecu(args) -> int:
    from ecu_ctrl.node import main as node_main

    return node_main(args.rest)


def cmd_sweep(args) -> int:
    from .sweep import main as sweep_main

    return sweep_main(args.rest)


def cmd_identify(args) -> int:
    from .identify import main as identify_main

    return identify_main(args.rest)


def cmd_calibrate(args) -> int:
    from .calibrate import main as calibrate_main

    return calibrate_main(args.rest)


def cmd_findings(args) -> int:
    from .findings import main as findings_main

    return findings_main(args.rest)


def cmd_demo(args) -> int:
    from .demo import main as demo_main

    return demo_main(args.rest)


def cmd_scenarios(args) -> int:
    from .scenario import load_scenario, packaged_scenarios

    for p in packaged_scenarios():
        scn = load_scenario(p)
        print(f"{p.stem:<34} {scn.platform:<5} {scn.cycle:<18} {scn.controller.get('type', '?')}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="btms", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("mil", help="run scenario(s) model-in-the-loop; several are overlaid")
    p.add_argument("scenario", nargs="+", help="scenario YAML file(s) or packaged names")
    p.add_argument("--out", help="run folder (default runs/<time>_mil_<name>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_mil)
    for name, func, helptext in (
            ("hil", cmd_hil, "run plant and ECU as two processes on the scenario's CAN bus, then report"),
            ("plant", cmd_plant, "the real-time plant process alone"),
            ("ecu", cmd_ecu, "the ECU process alone"),
            ("sweep", cmd_sweep, "run a set of scenarios and print the table of thesis Table 5.1"),
            ("identify", cmd_identify, "identify the control-oriented model against the high-fidelity plant"),
            ("calibrate", cmd_calibrate, "re-derive the 'thesis' plant parameter set from eq. 3.21"),
            ("findings", cmd_findings, "run the thesis's findings against their baselines; findings.json + table"),
            ("demo", cmd_demo, "the short HIL demo on the embedded defaults")):
        p = sub.add_parser(name, help=helptext, add_help=False)
        p.add_argument("rest", nargs=argparse.REMAINDER)
        p.set_defaults(func=func)
    p = sub.add_parser("scenarios", help="list the packaged scenarios")
    p.set_defaults(func=cmd_scenarios)
    return ap


#: sub-commands whose own argument parser reads everything after the sub-command's name
PASSTHROUGH = {"hil": cmd_hil, "plant": cmd_plant, "ecu": cmd_ecu, "sweep": cmd_sweep,
               "identify": cmd_identify, "demo": cmd_demo, "calibrate": cmd_calibrate,
               "findings": cmd_findings}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in PASSTHROUGH:     # argparse's REMAINDER would swallow their --options
        args = argparse.Namespace(func=PASSTHROUGH[argv[0]], rest=argv[1:])
    else:
        args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"btms: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("btms: interrupted; what was recorded so far is on disk", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
