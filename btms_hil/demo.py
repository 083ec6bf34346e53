"""The README's main job: a short HIL demo on the embedded defaults, ending with its report.

Plant and ECU run as two OS processes on SocketCAN ``vcan0`` (packaged scenario ``demo``: the
first 300 s of UDDS on the thesis-calibrated plant from a warm pack, NMPC with the fast solver
and its trip preview), then the thermostat runs the same scenario in MIL beside it, so the
report shows what prediction buys: the fan ramps before the hill, less time above 40 degC and
less fan effort (the table and ``demo_comparison.png``).  Where
this kernel has no vcan, the same two processes run inside the throw-away VM
(``launch_scripts/vcan-vm``) and the report is written on the host afterwards; where
neither is possible, both nodes run as threads on python-can's ``virtual`` bus and
the first line says so.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from dbc.node_runtime import ArgumentParser

from .validity import EXIT_INVALID

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "launch_scripts"


#: SCHED_FIFO of the plant inside the throw-away guest (its ECU at one less; the guest runs as
#: root): plant, ECU, recorder and launcher share its one vCPU, and without it the ECU's solve
#: and the recorder delay plant steps whenever the host leaves the guest less than a whole core
GUEST_RT_PRIORITY = 20


def _run(cmd: list[str]) -> int:
    return subprocess.call(cmd, cwd=ROOT)


def _prebuild_fast_nmpc() -> None:
    """Compile the fast NMPC's C kernel on the host (the guest sees the host's cache read-only
    and would otherwise compile it under emulation, ~20x slower, at every boot)."""
    try:
        from ecu_ctrl._fastnmpc import build

        build()
    except (ImportError, OSError) as exc:  # no compiler: the pure-Python kernel still works, slower
        print(f"demo: fast NMPC C kernel not built ({exc}); the ECU uses the pure-Python kernel", flush=True)


def main(argv=None) -> int:
    ap = ArgumentParser(prog="btms demo", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "btms_hil" / "scenarios" / "demo.yaml"))
    ap.add_argument("--out", default=str(ROOT / "runs" / "demo"))
    ap.add_argument("--in-process", action="store_true", help="skip CAN: both nodes on python-can's virtual bus")
    args = ap.parse_args(argv)
    out = Path(args.out)
    py = sys.executable
    hil = [py, "-m", "btms_hil.cli", "hil", args.scenario, "--out", str(out)]
    if out.exists():
        print(f"demo: replacing the previous demo run in {out}", flush=True)
    if args.in_process:
        mode = "in-process"
    elif _run([str(SCRIPTS / "vm" / "host-has-vcan"), "--setup", "--quiet"]) == 0:
        mode = "host"
    else:
        mode = "vm"
    if mode == "host":
        print("demo: plant and ECU as two processes on this host's SocketCAN vcan0", flush=True)
        rc = _run(hil + ["--force"])
    elif mode == "vm":
        if ROOT not in out.resolve().parents:
            print(f"demo: the run folder must be inside the project ({ROOT}): the VM shares only that "
                  f"folder read-write, got {out}", file=sys.stderr)
            return 2
        print("demo: this kernel has no CAN; plant and ECU run as two processes on a real vcan0 inside "
              "a throw-away qemu VM (launch_scripts/vcan-vm), the report is written here afterwards", flush=True)
        rc = _run(["bash", str(SCRIPTS / "vm" / "setup.sh")])
        _prebuild_fast_nmpc()
        if rc == 0:
            # record inside the VM (python there is ~20x slower), write the report here
            rc = _run([str(SCRIPTS / "vcan-vm"), "--timeout", "900", "--", str(SCRIPTS / "run-hil"),
                       args.scenario, "--out", str(out), "--force", "--no-report",
                       "--rt-priority", str(GUEST_RT_PRIORITY)])
            if rc == 0:
                rc = _run(hil + ["--report-only"])
        else:
            from .netns import unavailable

            if unavailable() is None:
                print("demo: the VM could not be set up; plant and ECU run as two processes on python-can's "
                      "udp_multicast in a private network namespace (only lo)", flush=True)
                mode = "netns"
                rc = _run(hil + ["--netns", "--force"])
            else:
                print("demo: the VM could not be set up; falling back to python-can's virtual bus", flush=True)
                mode = "in-process"
    if mode == "in-process":
        print("demo: NOTE - no SocketCAN here: plant and ECU run as threads in ONE process on python-can's "
              "virtual bus (not a real CAN interface)", flush=True)
        rc = _run(hil + ["--in-process", "--force"])
    report = out / "summary.txt"
    # the report's table (and its validity verdict: exit 4 = INVALID) was printed above by btms_hil.hil
    if rc in (0, EXIT_INVALID) and report.exists():
        compare_with_thermostat(Path(args.scenario), out)
        print(f"\ndemo: full report in {out / 'report.md'} (plots: mil_vs_hil.png, timing.png, "
              f"demo_comparison.png)")
    return rc


def thermostat_scenario(scn):
    """The demo's scenario with the thermostat (Prius rule) on the same fan, scored with the NMPC's weights."""
    score = {k: v for k, v in scn.controller.items() if k in ("lam", "gam", "temp_ref_c", "v_max_mps")}
    return scn.replace(name=f"{scn.name}_thermostat", controller={"type": "rule_based", **score})


def compare_with_thermostat(scenario: Path, out: Path) -> str:
    """The thermostat (Prius rule, the same fan) on the same scenario in MIL, beside the NMPC's
    HIL and MIL runs: one table (demo_summary.txt) and one plot (demo_comparison.png)."""
    import json
    import math

    from .mil import run_mil
    from .results import plot_runs, summary_table
    from .scenario import load_scenario

    scn = load_scenario(scenario)
    thermo = thermostat_scenario(scn)
    res = run_mil(thermo, out / "thermostat_mil", progress=False, label="MIL thermostat")
    report = json.loads((out / "hil.json").read_text())

    def nan(d: dict) -> dict:              # hil.json is strict JSON: null stands for NaN
        return {k: (math.nan if v is None else v) for k, v in d.items()}

    rows = [dict(nan(report["hil"]), label=f"HIL {scn.controller_spec.type}"),
            dict(nan(report["mil"]), label=f"MIL {scn.controller_spec.type}"), dict(res.summary)]
    table = summary_table(rows)
    (out / "demo_summary.txt").write_text(table + "\n")
    from .hil import read_csv
    from .results import RunRecord

    mil_nmpc = RunRecord(f"MIL {scn.controller_spec.type}", temp_limit_c=res.record.temp_limit_c,
                         temp_ref_c=res.record.temp_ref_c, meta={"reference_c": None})
    cols = read_csv(out / "mil" / "timeseries.csv")
    for i in range(cols["time_s"].size):
        mil_nmpc.append(**{k: float(cols[k][i]) for k in ("time_s", "module_temp_c", "inlet_temp_c", "current_a",
                                                           "speed_mps", "fan_velocity_mps", "tempering_power_w")})
    plot_runs([mil_nmpc, res.record], out / "demo_comparison.png",
              title=f"{scn.name}: NMPC with trip preview vs the thermostat (same plant, same fan)")
    print(f"\ndemo: the NMPC beside the thermostat ({thermo.name}, MIL)\n{table}", flush=True)
    return table


if __name__ == "__main__":
    sys.exit(main())
