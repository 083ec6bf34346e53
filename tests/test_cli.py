"""The `btms` command line end to end: MIL run folder, the Table 5.1 sweep, identification."""
import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
from _shared import budget

from ecu_ctrl.control_model import ControlModelParams

ROOT = Path(__file__).resolve().parents[1]


def btms(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "btms_hil.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=budget(timeout))


def test_mil_writes_timeseries_plot_and_summary(tmp_path):
    scn = tmp_path / "short.yaml"
    scn.write_text("name: short\ncycle: us06\nduration_s: 120\ncontroller: {type: rule_based}\n")
    r = btms("mil", str(scn), "--out", str(tmp_path / "run"), "--quiet")
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader((tmp_path / "run" / "timeseries.csv").open()))
    assert len(rows) == 121 and float(rows[-1]["time_s"]) == 120.0
    assert (tmp_path / "run" / "temperature_fan.png").stat().st_size > 10_000
    assert "peak T" in (tmp_path / "run" / "summary.txt").read_text()


def test_sweep_quick_prints_table_5_1_rows(tmp_path):
    r = btms("sweep", "--quick", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader((tmp_path / "table_5_1.csv").open()))
    assert [row["cycle"] for row in rows] == ["calgary_vancouver", "4xus06", "udds"]
    for row in rows:
        assert 0 < float(row["turnaround_mean_s"]) < 1.0
    assert "thesis TA" in r.stdout


@pytest.mark.slow
def test_identify_writes_parameters_the_ecu_loads(tmp_path):
    r = btms("identify", "--out", str(tmp_path), "--no-interval")
    assert r.returncode == 0, r.stderr
    phases = [line for line in r.stderr.splitlines() if line.startswith("btms identify: ")]
    assert any("recording the plant" in p for p in phases) and "validating on hwfet" in phases[-1], phases
    p = ControlModelParams.load(tmp_path / "control_model.yaml")
    assert p.a1 > 0 and p.a2 > 0 and 0.1 < p.m < 2.0
    report = json.loads((tmp_path / "identification.json").read_text())
    errors = {row["cycle"]: row["error_pct"] for row in report["validation"]}
    assert set(errors) == {"ftp75", "udds", "us06", "hwfet"}            # hwfet: not in the fit
    assert all(e < 2.0 for e in errors.values()), errors     # thesis: 0.474, 0.776, 1.56 %


def test_new_commands_reject_bad_input_with_one_line_and_status_2(tmp_path):
    r = btms("identify", "--from", str(tmp_path))                 # a folder without a run
    assert r.returncode == 2 and "timeseries.csv" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = btms("findings", "--jobs", "0")
    assert r.returncode == 2 and "--jobs" in r.stderr
    r = btms("identify", "--v-min", "5", "--v-max", "2")
    assert r.returncode == 2 and "v_min" in r.stderr


def test_one_command_table_is_the_parser_and_the_dispatch():
    """Every sub-command of `btms --help` is a COMMANDS entry whose function exists and parses its
    own --help (exit 0, its own usage line); nothing else is listed."""
    import contextlib
    import io

    from btms_hil import cli

    r = btms("--help")
    assert r.returncode == 0
    listed = set(r.stdout.split("{", 1)[1].split("}", 1)[0].split(","))
    assert listed == set(cli.COMMANDS)
    for name in cli.COMMANDS:
        out = io.StringIO()
        with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exc:
            cli.command(name)(["--help"])
        assert exc.value.code == 0 and f"usage: btms {name}" in out.getvalue().replace("\n", " "), name
    bad = btms("no-such-command")
    assert bad.returncode == 2 and "invalid choice: 'no-such-command'" in bad.stderr


def test_help_imports_neither_python_can_nor_numpy():
    """`btms --help` is the table alone: python-can pulls in asammdf (1.3 s measured with
    python -X importtime), numpy and matplotlib more; each command imports what it uses (a None
    entry is btms_schema.lazy_mdf's block, not an import)."""
    code = ("import sys, contextlib, io\nfrom btms_hil import cli\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n        cli.main(['--help'])\n    except SystemExit:\n        pass\n"
            "print(sorted(m for m in ('can', 'numpy', 'asammdf', 'matplotlib', 'dbc')\n"
            "             if sys.modules.get(m) is not None))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=budget(60))
    assert r.returncode == 0 and r.stdout.strip() == "[]", (r.stdout, r.stderr)


def test_default_run_folders_come_from_one_place():
    from btms_hil.runfolder import RUNS_DIR, default_run_dir

    p = default_run_dir("mil", "udds_nmpc")
    assert p.parent == RUNS_DIR and p.name.endswith("_mil_udds_nmpc") and len(p.name.split("_")[0]) == 15
    assert default_run_dir("sweep").name.endswith("_sweep")


def test_progress_prints_each_step_once_and_100_percent_once():
    """A non-TTY stream gets one line per 10 %; a caller that keeps polling update(0) after the
    end (the HIL supervision loop while the nodes stop) adds no more lines."""
    import io

    from btms_hil.progress import Progress

    out = io.StringIO()
    bar = Progress(50, "x", stream=out)
    for _ in range(50):
        bar.update()
    for _ in range(20):
        bar.update(0)
    lines = out.getvalue().splitlines()
    pcts = [int(line.split("]")[1].split("%")[0]) for line in lines]
    assert pcts == [2, *range(10, 101, 10)]          # the first update, then every 10 %, 100 % once
