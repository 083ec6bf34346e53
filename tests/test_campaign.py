"""btms campaign: matrix expansion, validation before running, Dask LocalCluster, Parquet, resume."""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from _shared import budget

from btms_schema import ConfigError

pytest.importorskip("dask.distributed")
pq = pytest.importorskip("pyarrow.parquet")

from btms_hil.campaign import load_campaign, read_results, run_campaign, write_results  # noqa: E402
from btms_hil.mil import run_mil  # noqa: E402
from btms_hil.scenario import load_scenario  # noqa: E402

# warm start just below the rule-based fan's 35 degC on-point, so v_max changes the outcome
CAMPAIGN = """\
base: udds_rule_based
set: {duration_s: 150, plant.initial_temp_c: 34.8}
matrix: {cycle: [udds, us06], controller.v_max_mps: [24, 50]}
"""


@pytest.fixture(scope="module")
def campaign_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("campaign")
    (d / "c.yaml").write_text(CAMPAIGN)
    camp = load_campaign(d / "c.yaml")
    stats = run_campaign(camp, d / "out", workers=2, progress=False)
    return d, camp, stats


def test_matrix_is_the_product_and_runs_on_two_workers(campaign_run):
    d, camp, stats = campaign_run
    assert stats["workers"] == 2 and stats["ran"] == 4 and stats["skipped"] == 0
    rows = read_results(d / "out" / "results.parquet")
    combos = {(r["param.cycle"], r["param.controller.v_max_mps"]) for r in rows}
    assert combos == {("udds", 24.0), ("udds", 50.0), ("us06", 24.0), ("us06", 50.0)}
    assert len({r["scenario_hash"] for r in rows}) == 4
    assert all(r["commit"] and r["commit"] != "unknown" for r in rows)
    # every row is the MIL run of its scenario, run here directly as the reference
    base = load_scenario("udds_rule_based")
    for r in rows:
        scn = base.replace(duration_s=150.0, cycle=r["param.cycle"],
                           plant=dict(base.mapping()["plant"], initial_temp_c=34.8),
                           controller=dict(base.controller, v_max_mps=r["param.controller.v_max_mps"]))
        ref = run_mil(scn, progress=False).summary
        for key in ("peak_temp_c", "final_temp_c", "fan_effort_m2ps", "final_soc"):
            assert math.isclose(r[key], ref[key], rel_tol=0, abs_tol=1e-12), (r["run"], key)
    # the matrix matters: a faster fan cools more on the same cycle
    by = {(r["param.cycle"], r["param.controller.v_max_mps"]): r for r in rows}
    assert by[("us06", 50.0)]["final_temp_c"] < by[("us06", 24.0)]["final_temp_c"]
    assert (d / "out" / "runs" / rows[0]["scenario_hash"] / "timeseries.csv").is_file()


def test_resume_skips_the_rows_already_in_the_table(campaign_run):
    d, camp, _ = campaign_run
    table = d / "out" / "results.parquet"
    rows = read_results(table)
    again = run_campaign(camp, d / "out", workers=2, progress=False)
    assert again["ran"] == 0 and again["skipped"] == 4
    assert read_results(table) == rows                      # untouched
    dropped = rows[1]["scenario_hash"]
    write_results(table, [r for r in rows if r["scenario_hash"] != dropped])
    third = run_campaign(camp, d / "out", workers=1, progress=False)
    assert third["ran"] == 1 and third["skipped"] == 3
    after = read_results(table)
    assert sorted(r["scenario_hash"] for r in after) == sorted(r["scenario_hash"] for r in rows)
    redo = next(r for r in after if r["scenario_hash"] == dropped)
    old = next(r for r in rows if r["scenario_hash"] == dropped)
    assert redo["peak_temp_c"] == old["peak_temp_c"]


@pytest.mark.parametrize("matrix, line", [
    ("{cycle: [udds], controller.v_maxx_mps: [24]}",
     r"^btms: c\.yaml: matrix\.controller\.v_maxx_mps: 24: controller\.v_maxx_mps: "
     r"unknown key \(did you mean 'v_max_mps'\?\)"),
    ("{plant.initial_soc: [0.5, 0.99]}",
     r"^btms: c\.yaml: matrix\.plant\.initial_soc: 0\.99: .*allowed: 0\.2 \.\. 0\.9"),
    ("{cycle: [udds, nocycle]}", r"^btms: c\.yaml: matrix\.cycle: 'nocycle': cycle: unknown drive cycle"),
])
def test_a_bad_matrix_key_is_one_line_and_exit_2_before_anything_runs(tmp_path, matrix, line):
    (tmp_path / "c.yaml").write_text(f"base: udds_rule_based\nmatrix: {matrix}\n")
    r = subprocess.run([sys.executable, "-m", "btms_hil.cli", "campaign", "c.yaml", "--out", "out"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=budget(120))
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1, r.stderr
    assert __import__("re").match(line, r.stderr), r.stderr
    assert not (tmp_path / "out").exists()


def test_sweep_rows_on_dask_equal_the_serial_sweep(tmp_path):
    from btms_hil.sweep import run_sweep

    base = load_scenario("udds_nmpc")
    rows = [(("udds", 10, 10, 0, 24), 0.0), (("us06", 10, 10, 0, 50), 0.0)]
    serial = run_sweep(base, rows, "fast", tmp_path / "serial", duration_s=120.0, progress=False)
    parallel = run_sweep(base, rows, "fast", tmp_path / "dask", duration_s=120.0, progress=False, workers=2)
    assert len(parallel) == len(serial) == 2
    for a, b in zip(serial, parallel):
        for key in ("algorithm", "cycle", "horizon_s", "w1", "w2", "v_max_mps"):
            assert a[key] == b[key]
        for key in ("peak_temp_c", "time_above_40_s", "fan_effort_m2ps"):
            assert math.isclose(a[key], b[key], rel_tol=0, abs_tol=1e-12), key
    assert serial[0]["fan_effort_m2ps"] != serial[1]["fan_effort_m2ps"]    # the rows differ
    assert (tmp_path / "dask" / "01_udds_N10_w10_0_V24_fast" / "timeseries.csv").is_file()


# ------------------------------------------------------------------ campaigns that hold up
def _one_cell_fails(tmp_path):
    """Two cells, one on a CSV cycle that passes validation and then vanishes before the runs
    (shared storage changed under the campaign): a real run-time failure in the worker."""
    from plant_sim.drive_cycles import DriveCycle

    csv = DriveCycle.load("udds").truncated(30.0).to_csv(tmp_path / "short.csv")
    (tmp_path / "c.yaml").write_text(f"base: udds_rule_based\nset: {{duration_s: 30}}\n"
                                     f"matrix: {{cycle: [udds, '{csv}']}}\n")
    camp = load_campaign(tmp_path / "c.yaml")
    Path(csv).unlink()
    return camp, csv


@pytest.mark.slow      # two LocalCluster start-ups, ~5-15 s each on two shared cores
def test_a_failing_cell_is_an_error_row_the_others_finish_and_a_rerun_retries_only_it(tmp_path):
    camp, csv = _one_cell_fails(tmp_path)
    out = tmp_path / "out"
    stats = run_campaign(camp, out, workers=1, progress=False)
    assert (stats["ran"], stats["failed"]) == (1, 1)
    rows = {r["param.cycle"]: r for r in read_results(out / "results.parquet")}
    ok, bad = rows["udds"], rows[str(csv)]
    assert ok["status"] == "ok" and ok["peak_temp_c"] > 0
    assert bad["status"] == "error" and "short.csv" in bad["error"] and bad["peak_temp_c"] is None
    tb = (out / "runs" / bad["scenario_hash"] / "traceback.txt").read_text()
    assert "Traceback" in tb and "short.csv" in tb
    for r in (ok, bad):        # each run folder keeps the scenario it ran, expanded
        text = (out / "runs" / r["scenario_hash"] / "scenario.yaml").read_text()
        scn = yaml.safe_load(text)
        assert scn["cycle"] == r["param.cycle"] and scn["duration_s"] == 30
        assert camp.base_dir in text.splitlines()[0]          # where its relative paths resolve
    assert (out / "runs" / bad["scenario_hash"] / "INCOMPLETE").is_file()
    assert not (out / "runs" / ok["scenario_hash"] / "INCOMPLETE").exists()
    # the cycle is back: a rerun skips the finished cell and reruns the failed one
    from plant_sim.drive_cycles import DriveCycle
    DriveCycle.load("udds").truncated(30.0).to_csv(csv)
    again = run_campaign(camp, out, workers=1, progress=False)
    assert (again["skipped"], again["ran"], again["failed"]) == (1, 1, 0)
    after = read_results(out / "results.parquet")
    assert len(after) == 2 and {r["status"] for r in after} == {"ok"}
    assert next(r for r in after if r["param.cycle"] == "udds") == ok          # untouched
    assert not (out / "runs" / bad["scenario_hash"] / "INCOMPLETE").exists()


@pytest.mark.slow      # the CLI's imports and a LocalCluster in a subprocess, ~10-25 s on two shared cores
def test_the_command_exits_1_and_says_how_many_runs_failed(tmp_path):
    """The failure here: one cell's run folder is taken by files that are no run (a campaign
    never overwrites them), which only the worker finds out when it starts the run."""
    (tmp_path / "c.yaml").write_text("base: udds_rule_based\nset: {duration_s: 20}\nmatrix: {cycle: [udds, us06]}\n")
    camp = load_campaign(tmp_path / "c.yaml")
    taken = tmp_path / "out" / "runs" / camp.runs[1].scenario_hash
    taken.mkdir(parents=True)
    (taken / "notes.txt").write_text("mine\n")
    r = subprocess.run([sys.executable, "-m", "btms_hil.cli", "campaign", "c.yaml", "--out", "out",
                        "--workers", "1", "--quiet"], cwd=tmp_path, capture_output=True, text=True, timeout=budget(300))
    assert r.returncode == 1, r.stderr
    assert "1 of 2 runs failed" in r.stderr and "1 ran" in r.stdout
    assert (taken / "notes.txt").read_text() == "mine\n"
    assert "not a run folder" in (taken / "traceback.txt").read_text()


@pytest.mark.slow      # a scheduler and two worker processes, ~10 s on two shared cores
def test_workers_on_another_commit_are_refused_before_anything_runs(tmp_path):
    """A scheduler with two real worker processes: one from this checkout, one whose reported
    code version is faked through $BTMS_CODE_VERSION (what a worker on another commit reports)."""
    from dask.distributed import Client, LocalCluster

    from btms_hil.campaign import CODE_VERSION_ENV, code_version

    (tmp_path / "c.yaml").write_text("base: udds_rule_based\nset: {duration_s: 30}\nmatrix: {cycle: [udds]}\n")
    camp = load_campaign(tmp_path / "c.yaml")
    env = dict(os.environ, **{CODE_VERSION_ENV: "0123456789ab-other"})
    env.pop("BTMS_PLANT_KERNEL", None)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        other = subprocess.Popen([sys.executable, "-m", "dask", "worker", cluster.scheduler_address,
                                  "--nthreads", "1", "--no-dashboard", "--host", "127.0.0.1"],
                                 env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            with Client(cluster.scheduler_address) as c:
                c.wait_for_workers(2, timeout=budget(120))
            with pytest.raises(ConfigError, match=r"workers on other code than this client .*runs "
                                                  r"0123456789ab-other \(allowed"):
                run_campaign(camp, tmp_path / "out", scheduler=cluster.scheduler_address, progress=False)
        finally:
            other.terminate()
            other.wait(timeout=budget(60))
        assert not (tmp_path / "out" / "results.parquet").exists()
    assert code_version() != "0123456789ab-other"          # the client reported its own, real one
