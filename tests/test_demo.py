"""`make demo`'s command end to end (in-process, a shortened copy of the packaged scenario): the
HIL report, then the thermostat beside the NMPC in MIL (demo_summary.txt, demo_comparison.png)."""
import subprocess
import sys
from pathlib import Path

import pytest
from _shared import budget, scaled_realtime_factor

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_demo_shows_hil_mil_and_the_thermostat(tmp_path):
    src = (ROOT / "btms_hil" / "scenarios" / "demo.yaml").read_text()
    scn = tmp_path / "demo.yaml"
    rtf = scaled_realtime_factor(20.0)          # 20x on the idle reference host, slower on a busier one
    scn.write_text(src.replace("duration_s: 300", "duration_s: 40").replace("realtime_factor: 1.0",
                                                                              f"realtime_factor: {rtf}"))
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "btms_hil.demo", "--in-process", "--scenario", str(scn), "--out",
                        str(out)], cwd=ROOT, capture_output=True, text=True, timeout=budget(600))
    # exit 4: the HIL run completed but is INVALID (a loaded host): the demo still shows its comparison
    assert r.returncode in (0, 4), r.stderr[-2000:]
    assert ("demo: INVALID: " in r.stdout) == (r.returncode == 4)
    rows = (out / "demo_summary.txt").read_text().splitlines()[2:]
    assert [row.split()[:2] for row in rows] == [["HIL", "nmpc"], ["MIL", "nmpc"], ["MIL", "thermostat"]]
    peak = [float(row.split()[2]) for row in rows]
    assert abs(peak[0] - peak[1]) < 0.01                       # HIL and MIL run the same ECU
    assert (out / "demo_comparison.png").stat().st_size > 10_000
    assert "NMPC beside the thermostat" in r.stdout and not (out / "INCOMPLETE").exists()


def test_the_demo_scenario_tells_what_its_report_shows():
    """The demo's story in MIL (0.2 s): its NMPC with the trip preview keeps the module below 40 degC
    where the thermostat on the same 50 m/s fan passes it, and spends less fan energy doing so."""
    from btms_hil.demo import thermostat_scenario
    from btms_hil.mil import run_mil
    from btms_hil.scenario import load_scenario

    scn = load_scenario(str(ROOT / "btms_hil" / "scenarios" / "demo.yaml"))
    nmpc = run_mil(scn, None, progress=False).summary
    thermo = run_mil(thermostat_scenario(scn), None, progress=False).summary
    print(f"NMPC peak {nmpc['peak_temp_c']:.2f} degC, {nmpc['fan_energy_wh']:.1f} Wh; thermostat "
          f"{thermo['peak_temp_c']:.2f} degC ({thermo['time_above_limit_s']:.0f} s above 40), "
          f"{thermo['fan_energy_wh']:.1f} Wh")
    assert nmpc["time_above_limit_s"] == 0 and nmpc["peak_temp_c"] < 40.0 - 0.5 < thermo["peak_temp_c"]
    assert thermo["time_above_limit_s"] > 0
    assert nmpc["fan_energy_wh"] < 0.75 * thermo["fan_energy_wh"]
