"""The thesis's HIL experiment as published: README.md's table is what the committed
benchmarks/hil_experiment.json renders, the JSON is the experiment the README describes, and
its MIL numbers still come out of the code.

Timings are the record of one measured run on a shared machine: printed with the load, never
compared.  The MIL twins are deterministic (the same scenario, the same EcuApplication, the C
kernel of the C/GMRES solver): peak temperature and fan effort are recomputed for the two
short runs and compared with a relative tolerance of 1e-6 (room for another libm).
"""
from __future__ import annotations

import copy
from pathlib import Path

import pytest
from _bench import bench_module

ROOT = Path(__file__).resolve().parents[1]
THESIS_TEXT = ROOT / "tests" / "data" / "thesis_excerpts.txt"   # copied from the seed, provenance inside




render = bench_module("render")
experiment = bench_module("hil_experiment")
EXP = render.load_json(render.EXPERIMENT_RESULTS)


def test_readme_block_is_what_the_committed_json_renders():
    text = render.MAIN_README.read_text()
    assert text == render.rendered_experiment(text, EXP), (
        "README.md's hil-experiment block drifted from benchmarks/hil_experiment.json: run benchmarks/render.py")


def test_render_reacts_to_the_json():
    changed = copy.deepcopy(EXP)
    changed["runs"][0]["hil"]["peak_temp_c"] += 1.0
    assert render.block_hil_experiment(changed) != render.block_hil_experiment(EXP)


def test_the_json_is_the_experiment_the_readme_describes():
    runs = {r["id"]: r for r in EXP["runs"]}
    assert set(runs) == set(experiment.RUNS_PLAN)
    for r in runs.values():
        h = r["hil"]       # every sample was solved, fell back (no measurements) or was skipped (an overrun)
        assert h["turnaround_samples"] + h["meas_invalid_steps"] + h["ecu_overruns"] >= r["duration_s"] - 2
        print(f"{r['id']}: turnaround p50 {r['hil']['turnaround_p50_ms']:.3f} ms, load {r['load_start']} "
              f"-> {r['load_end']}")
    for run_id in ("vm_us06", "vm_udds_window"):      # a real vcan0, two processes, real time
        r = runs[run_id]
        assert (r["bus"], r["mode"], r["realtime_factor"]) == ("socketcan:vcan0", "processes", 1.0)
    us06_s = experiment.experiment_scenario("vm_us06").drive_cycle().duration_s
    assert runs["vm_us06"]["window_s"] == 0 and runs["vm_us06"]["duration_s"] >= us06_s      # US06 whole
    for run_id in ("host_udds", "host_us06", "host_calgary_vancouver", "host_calgary_vancouver_50x"):
        r = runs[run_id]
        assert r["mode"] == "processes" and r["bus"].startswith("udp_multicast:") and r["window_s"] == 0
        assert r["duration_s"] >= experiment.experiment_scenario(run_id).drive_cycle().duration_s


def test_the_quoted_statement_is_the_thesis_s():
    """The README quotes the thesis word for word (its text writes the unit in LaTeX)."""
    flat = " ".join(THESIS_TEXT.read_text().split()).replace("$", "")
    assert EXP["thesis_turnaround"]["quote"].replace("10μs", "10\\mu s") in flat
    assert "5.2.2" in EXP["thesis_turnaround"]["where"]


@pytest.mark.parametrize("run_id", ["vm_udds_window", "host_us06"])
def test_mil_numbers_come_out_of_the_code(run_id, tmp_path):
    from btms_hil.mil import run_mil

    r = next(x for x in EXP["runs"] if x["id"] == run_id)
    res = run_mil(experiment.experiment_scenario(run_id), tmp_path / "mil", progress=False)
    assert res.summary["peak_temp_c"] == pytest.approx(r["mil"]["peak_temp_c"], rel=1e-6)
    assert res.summary["fan_effort_m2ps"] == pytest.approx(r["mil"]["fan_effort_m2ps"], rel=1e-6)
