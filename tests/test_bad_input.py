"""Bad input is stopped at the door: every command, one line `FILE: KEY: problem (allowed: ...)`,
exit 2, nothing written, in bounded time and memory whatever the input."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from _shared import budget

from btms_hil.scenario import load_scenario
from btms_schema import ConfigError
from btms_schema.scenario import DEFAULT_COMMAND_PERIOD_S
from dbc import cycle_time_s

ROOT = Path(__file__).resolve().parents[1]
GOOD = ("name: ok\ncycle: udds\nduration_s: 5\nplant: {initial_temp_c: 30}\ncontroller: {type: rule_based}\n"
        "rig: {interface: virtual, channel: vcan0}\n")

ALIAS_BOMB = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{c}: &{c} [{', '.join(['*' + p] * 9)}]\n" for p, c in zip("abcdefgh", "bcdefghi")) + "name: *i\n"

# (file content, what the one-line message must contain)
CORPUS = {
    "empty": ("", "empty scenario file"),
    "comments_only": ("# nothing here\n", "empty scenario file"),
    "not_a_mapping": ("- a\n- b\n", "top level must be a mapping"),
    "duplicate_key": ("name: a\nname: b\n", "line 2: duplicate key 'name' (allowed: each key once)"),
    "unknown_key": ("colour: blue\n", "colour: unknown key"),
    "wrong_type": ("duration_s: soon\n", "duration_s: expected a number"),
    "nan": ("plant: {cabin_temp_c: .nan}\n", "plant.cabin_temp_c: expected a finite number"),
    "inf": ("duration_s: .inf\n", "duration_s: expected a finite number"),
    "range": ("plant: {cabin_temp_c: 99}\n", "plant.cabin_temp_c: 99.0 is out of range (allowed: -30.0 .. 50.0)"),
    "controller_range": ("controller: {type: pid, tau_c_s: -3}\n", "controller.tau_c_s: -3.0 is out of range"),
    "controller_cross": ("controller: {type: rule_based, on_temp_c: 30}\n", "off_temp_c: 33.0 must be below"),
    "dp_range": ("controller: {type: dp, dp_levels: 1}\n", "controller.dp_levels: 1 is out of range"),
    "ev_on_phev": ("controller: {type: ev_pid}\n", "controller.type: ev_pid is a EV controller"),
    "sample_s_moved": ("controller: {type: nmpc, sample_s: 2}\n", "controller.sample_s: unknown key (allowed: the "
                                                                  "controller's sample time is rig.command_period_s)"),
    "period_range": ("rig: {command_period_s: 0}\n", "rig.command_period_s: 0.0 is out of range (allowed: 0.0 < value"),
    "name_escapes": ("name: ../../x\n", "name: '../../x' cannot name a run folder"),
    "name_too_long": ("name: " + "n" * 300 + "\n", "cannot name a run folder"),
    "alias_bomb": (ALIAS_BOMB, "i[1]: line 9: more than 64 YAML aliases"),           # names the key
    "deep_nesting": ("a: " + "[" * 5000 + "]" * 5000 + "\n", "nested deeper than 16 levels"),
    "garbage": (b"\x00\x01\x02\xff\xfe binary", "not UTF-8 text"),
    "latin1": ("name: caf\xe9\n".encode("latin-1"), "not UTF-8 text"),
    "huge": ("name: x\n" + "# padding\n" * 200_000, "larger than 1024 KiB"),
    "unknown_cycle": ("cycle: nowhere\n", "cycle: unknown drive cycle 'nowhere'"),
    "cycle_repeats": ("cycle: 100000000xudds\n", "cycle: '100000000xudds': 100000000 repeats (allowed: 1..100xNAME)"),
    "fault_kind": ("faults: [{kind: lose}]\n", "faults[0].kind: 'lose' is not allowed (allowed: loss | delay"),
    "control_model_missing": ("control_model: no_such_model\n", "control_model: 'no_such_model' is not a packaged "
                                                                "control model"),
    "control_model_file_missing": ("control_model: ./missing.yaml\n", "control_model: './missing.yaml': no such file"),
    "bus_log_escapes": ("rig: {bus_log: ../../x.log}\n", "rig: bus_log: '../../x.log' leaves the run folder"),
    "bus_log_absolute": ("rig: {bus_log: /tmp/x.log}\n", "rig: bus_log: '/tmp/x.log' leaves the run folder"),
}


def _write(tmp_path: Path, key: str) -> Path:
    text, _ = CORPUS[key]
    p = tmp_path / f"{key}.yaml"
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return p


@pytest.mark.parametrize("key", sorted(CORPUS))
def test_corpus_is_stopped_with_one_line_naming_file_and_key(tmp_path, key):
    p = _write(tmp_path, key)
    t0 = time.perf_counter()
    with pytest.raises(ConfigError) as exc:
        load_scenario(p)
    assert time.perf_counter() - t0 < 5.0                          # bounded: no input takes long
    msg = str(exc.value)
    assert msg.startswith(f"{p}:") and "\n" not in msg and len(msg) < 400, msg
    assert CORPUS[key][1] in msg, msg


def test_yaml_12_numbers_and_packaged_resources_resolve_from_anywhere(tmp_path):
    """1e-2 is a number (YAML 1.1 reads it as a string); a copied packaged scenario keeps its
    packaged control model (resolved by name, not next to the copy)."""
    from ecu_ctrl.control_model import ControlModelParams
    from ecu_ctrl.registry import CONTROL_MODEL_DIR

    copy = tmp_path / "mine.yaml"
    copy.write_text((ROOT / "btms_hil" / "scenarios" / "udds_warm_nmpc.yaml").read_text())
    scn = load_scenario(copy)
    assert scn.control_model in ("control_model", "control_model_thesis")      # a packaged name, not a path
    assert scn.control_model_params == ControlModelParams.load(CONTROL_MODEL_DIR / f"{scn.control_model}.yaml")
    p = tmp_path / "num.yaml"
    p.write_text(GOOD.replace("duration_s: 5", "duration_s: 5e0").replace("initial_temp_c: 30", "initial_temp_c: 3e1"))
    s = load_scenario(p)
    assert s.duration_s == 5.0 and s.plant.initial_temp_c == 30.0


def _good(tmp_path: Path) -> Path:
    p = tmp_path / "good.yaml"
    p.write_text(GOOD)
    return p


@pytest.mark.parametrize("bad, needle", [
    ("a1: .nan\n", "a1: expected a finite number"),
    ("a1: 1e-6\na2: -2e-4\n", "a2: -0.0002 is out of range (allowed: > 0 (forced convection))"),
    ("a1: 1e-6\nwho: me\n", "who: unknown key"),
    ("", "empty control-model file"),
])
def test_control_model_file_is_validated(tmp_path, bad, needle):
    cm = tmp_path / "cm.yaml"
    cm.write_text(bad)
    p = tmp_path / "s.yaml"
    p.write_text(GOOD + "control_model: cm.yaml\n")
    with pytest.raises(ConfigError, match="^" + str(cm).replace(".", r"\.") + ": ") as exc:
        load_scenario(p)
    assert needle in str(exc.value)


def test_default_command_period_is_the_dbc_cycle_time():
    assert DEFAULT_COMMAND_PERIOD_S["phev"] == cycle_time_s("ECU_FAN_COMMAND")


def _btms(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "btms_hil.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=budget(timeout), stdin=subprocess.DEVNULL)


COMMANDS = {
    "mil": lambda p, out: ["mil", str(p), "--out", str(out), "--quiet"],
    "hil": lambda p, out: ["hil", str(p), "--out", str(out), "--in-process", "--quiet"],
    "plant": lambda p, out: ["plant", str(p), "--out", str(out)],
    "ecu": lambda p, out: ["ecu", str(p), "--out", str(out)],
}


@pytest.mark.parametrize("key", ["empty", "duplicate_key", "alias_bomb", "garbage", "controller_range",
                                 "name_escapes"])
@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_stops_bad_input_at_the_door(tmp_path, key, command):
    p = _write(tmp_path, key)
    out = tmp_path / "out"
    r = _btms(*COMMANDS[command](p, out))
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert str(p) in lines[0] and CORPUS[key][1] in lines[0], lines[0]
    assert not out.exists()                                     # nothing written


@pytest.mark.parametrize("args, needle", [
    (["hil", "demo", "--rt-priority", "500"], "--rt-priority: 500 is out of range (allowed: 1..99)"),
    (["mil", "no_such_scenario"], "no_such_scenario: no such scenario file or packaged scenario"),
    (["mil", "demo", "--bogus"], "unrecognized arguments: --bogus"),
])
def test_bad_options_are_one_line_exit_2(args, needle):
    r = _btms(*args)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    line, = r.stderr.strip().splitlines()
    assert needle in line, line


@pytest.mark.slow
def test_run_folders_are_never_overwritten_silently(tmp_path):
    p = _good(tmp_path)
    out = tmp_path / "run"
    assert _btms("mil", str(p), "--out", str(out), "--quiet").returncode == 0
    assert not (out / "INCOMPLETE").exists()                    # complete: the marker is gone
    r = _btms("mil", str(p), "--out", str(out), "--quiet")
    assert r.returncode == 2 and "run folder exists (allowed: a new folder, or --force" in r.stderr
    assert _btms("mil", str(p), "--out", str(out), "--quiet", "--force").returncode == 0
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "thesis.tex").write_text("precious")
    r = _btms("mil", str(p), "--out", str(tmp_path / "notes"), "--force", "--quiet")
    assert r.returncode == 2 and "not a run folder" in r.stderr
    assert (tmp_path / "notes" / "thesis.tex").read_text() == "precious"
    f = tmp_path / "afile"
    f.write_text("x")
    r = _btms("mil", str(p), "--out", str(f), "--quiet")
    assert r.returncode == 2 and "--out names a file" in r.stderr


def test_two_scenarios_with_one_name_are_refused_before_running(tmp_path):
    p = _good(tmp_path)
    q = tmp_path / "same.yaml"
    q.write_text(GOOD)
    r = _btms("mil", str(p), str(q), "--out", str(tmp_path / "cmp"), "--quiet")
    assert r.returncode == 2 and "name: 'ok' is given twice" in r.stderr
    assert not (tmp_path / "cmp").exists()


@pytest.mark.parametrize("content, needle", [
    (b"time_s,speed_mps\n0,\xff\xfe\n", "not UTF-8 text"),
    (b"\x00\x01garbage", "binary data (NUL byte)"),
    (b"time_s,speed_mps\n0,1\n1,nan\n", "line 3"),
    (b"time_s,speed_mps\n0,1\n0,2\n", "line 3"),
    (b"speed,time\n0,1\n", "header"),
    (b"", "empty file"),
])
def test_user_cycle_csv_is_validated(tmp_path, content, needle):
    (tmp_path / "c.csv").write_bytes(content)
    p = tmp_path / "s.yaml"
    p.write_text(GOOD.replace("cycle: udds", "cycle: c.csv"))
    with pytest.raises(ConfigError) as exc:
        load_scenario(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: cycle: ") and needle in msg and "\n" not in msg, msg


# ------------------------------------------------------------------ issue 20: the new kinds of bad input

def _one_line_exit_2(r, *needles):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def _fmu_scenario(tmp_path: Path, kind: str) -> Path:
    import zipfile

    fmu = tmp_path / f"{kind}.fmu"
    if kind == "text":
        fmu.write_text("not an FMU\n")
    else:
        with zipfile.ZipFile(fmu, "w") as z:
            z.writestr("binaries/readme.txt", "no model description here")
    p = tmp_path / f"{kind}.yaml"
    p.write_text(GOOD.replace("plant: {initial_temp_c: 30}", f"plant: {{model: fmu, fmu_path: {fmu.name}}}"))
    return p


@pytest.mark.parametrize("kind, needle", [("text", "not a zip archive"),
                                          ("zip", "a zip without modelDescription.xml")])
@pytest.mark.parametrize("command", ["mil", "hil"])
def test_a_bad_fmu_plant_is_refused_before_the_run_folder_exists(tmp_path, kind, needle, command):
    pytest.importorskip("fmpy")
    p = _fmu_scenario(tmp_path, kind)
    out = tmp_path / "out"
    _one_line_exit_2(_btms(*COMMANDS[command](p, out)), f"{p}: plant.fmu_path: ", needle)
    assert not out.exists()                                     # no INCOMPLETE folder left behind


@pytest.fixture
def unwritable(tmp_path) -> Path:
    """A folder this process cannot write in: a chmod-0555 one, or under /sys for root (who
    writes anywhere chmod allows nothing)."""
    import os

    if os.geteuid() == 0:
        return Path("/sys/btms_no_write")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    return ro / "out"


def _small_candump(path: Path, frames: int = 50) -> Path:
    lines = [f"({1000 + 0.01 * i:.6f}) vcan0 {0x100 + i % 3:03X}#0001020304050607 R\n" for i in range(frames)]
    path.write_text("".join(lines))
    return path


@pytest.mark.parametrize("command", ["mil", "hil", "identify", "export-fmu", "export-mdf", "campaign", "test",
                                     "sweep"])
def test_an_unwritable_out_is_refused_first(tmp_path, unwritable, command):
    good = _good(tmp_path)
    camp = tmp_path / "c.yaml"
    camp.write_text(f"base: {good}\nmatrix: {{duration_s: [2, 3]}}\n")
    args = {"mil": ["mil", str(good), "--out", str(unwritable), "--quiet"],
            "hil": ["hil", str(good), "--in-process", "--out", str(unwritable), "--quiet"],
            "identify": ["identify", "--out", str(unwritable)],
            "export-fmu": ["export-fmu", "udds_rule_based", str(unwritable / "plant.fmu")],
            "export-mdf": ["export-mdf", str(_small_candump(tmp_path / "bus.log")), "--out",
                           str(unwritable / "x.mf4")],
            "campaign": ["campaign", str(camp), "--out", str(unwritable), "--quiet"],
            "test": ["test", "baseline", "--out", str(unwritable), "--quiet"],
            "sweep": ["sweep", "--quick", "--out", str(unwritable)]}[command]
    if command == "export-fmu":
        pytest.importorskip("pythonfmu")
    _one_line_exit_2(_btms(*args), "cannot write in", "(allowed: a folder you can write to)")


def _bad_logs(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """name -> (log file, what the one line must say)."""
    import can

    from dbc.buslog import open_bus_logger

    good_log = _small_candump(tmp_path / "good.log")
    blf = tmp_path / "good.blf"
    with open_bus_logger(blf, "vcan0") as w:
        for msg in can.LogReader(str(good_log)):
            w.on_message_received(msg)
    cases = {
        "png_named_blf": (b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR" + bytes(64), ".blf", "not a Vector BLF file"),
        "csv_named_log": (b"time_s,module_temp_c\n0,30\n1,31\n", ".log", "line 1: not a candump -L frame"),
        "candump_named_asc": (good_log.read_bytes(), ".asc", "no Vector ASC frame lines"),
        "empty_log": (b"", ".log", "empty file, no CAN frames"),
        "truncated_candump": (good_log.read_bytes()[:-20], ".log", "truncated: the last line is cut off after 49"),
        "truncated_blf": (blf.read_bytes()[: blf.stat().st_size // 2], ".blf", "truncated:"),
    }
    out = {}
    for name, (data, suffix, needle) in cases.items():
        p = tmp_path / f"{name}{suffix}"
        p.write_bytes(data)
        out[name] = (p, needle)
    return out


BAD_LOGS = ("png_named_blf", "csv_named_log", "candump_named_asc", "empty_log", "truncated_candump",
            "truncated_blf")


@pytest.mark.parametrize("name", BAD_LOGS)
def test_a_bad_bus_log_is_refused_before_decoding(tmp_path, name):
    """The format the suffix names, emptiness and truncation are checked on the file itself; the
    in-process check is the one identify --from and export-mdf call (both below)."""
    from dbc.buslog import DecodedLog, check_bus_log_file

    path, needle = _bad_logs(tmp_path)[name]
    for check in (check_bus_log_file, DecodedLog):
        with pytest.raises(ConfigError) as exc:
            check(path)
        assert str(exc.value).startswith(f"{path}: ") and needle in str(exc.value), str(exc.value)


@pytest.mark.parametrize("name", ["png_named_blf", "csv_named_log", "empty_log", "truncated_candump"])
@pytest.mark.parametrize("command", ["identify", "export-mdf"])
def test_identify_and_export_mdf_stop_a_bad_bus_log_with_one_line(tmp_path, name, command):
    path, needle = _bad_logs(tmp_path)[name]
    out = tmp_path / "out"
    args = (["identify", "--from", str(path), "--out", str(out)] if command == "identify"
            else ["export-mdf", str(path), "--out", str(out / "x.mf4")])
    _one_line_exit_2(_btms(*args), str(path), needle)
    assert not out.exists()


def test_a_complete_candump_log_passes_the_check_with_its_frame_count(tmp_path):
    from dbc.buslog import check_bus_log_file

    assert check_bus_log_file(_small_candump(tmp_path / "bus.log", 37)) == 37


def test_an_excel_csv_utf8_file_with_bom_and_crlf_is_accepted(tmp_path):
    """Excel's "CSV UTF-8" starts with a byte-order mark and ends lines with CRLF: a drive cycle
    and a recording read as the plain file would."""
    from btms_hil.identify import COLUMNS, load_run

    (tmp_path / "c.csv").write_bytes(b"\xef\xbb\xbftime_s,speed_mps\r\n0,0\r\n1,2.5\r\n2,3\r\n")
    p = tmp_path / "s.yaml"
    p.write_text(GOOD.replace("cycle: udds", "cycle: c.csv").replace("duration_s: 5", "duration_s: 0"))
    cycle = load_scenario(p).drive_cycle()
    assert list(cycle.speed_mps) == [0.0, 2.5, 3.0]
    rows = [[float(k), 30 + 0.1 * k, 25.0, 10.0 * (-1) ** k, 2.0 + k] for k in range(6)]
    head = ",".join(COLUMNS)
    body = "".join(",".join(f"{v:g}" for v in r) + "\r\n" for r in rows)
    rec_csv = tmp_path / "rec.csv"
    rec_csv.write_bytes(b"\xef\xbb\xbf" + (head + "\r\n" + body).encode())
    plain = tmp_path / "plain.csv"
    plain.write_text(head + "\n" + body.replace("\r\n", "\n"))
    a, b = load_run(rec_csv), load_run(plain)
    assert a.module_temp_c.tolist() == b.module_temp_c.tolist() and a.time_s.size == 6


def test_hil_bus_log_option_cannot_leave_the_run_folder(tmp_path):
    out = tmp_path / "deep" / "run"
    _one_line_exit_2(_btms("hil", str(_good(tmp_path)), "--in-process", "--bus-log", "../../escaped.log",
                           "--out", str(out), "--quiet"), "btms hil: --bus-log: '../../escaped.log' leaves")
    assert not (tmp_path / "escaped.log").exists() and not out.exists()


@pytest.mark.parametrize("args, needle", [
    (["test", "loss_20pct", "--realtime-factor", "0"], "--realtime-factor 0: "),
    (["test", "no_such_case"], "no_such_case: no such case file or packaged case (allowed: a YAML path or one of"),
])
def test_test_command_options_are_checked(tmp_path, args, needle):
    out = tmp_path / "out"
    line = _one_line_exit_2(_btms(*args, "--out", str(out)), needle)
    assert "realtime_factor" in line or "no_such_case" in line
    assert not out.exists()


def test_an_expectation_no_value_can_meet_is_refused(tmp_path):
    case = tmp_path / "case.yaml"
    case.write_text("name: c\nscenario: demo\nexpect: {safe_fan_s: {min: 5, max: 1}}\n")
    out = tmp_path / "out"
    _one_line_exit_2(_btms("test", str(case), "--out", str(out)),
                     f"{case}: expect.safe_fan_s: min 5 is above max 1")
    assert not out.exists()


def test_a_huge_campaign_is_refused_before_its_combinations_are_validated(tmp_path):
    """10^6 combinations: refused by the count (MAX_RUNS), not validated one by one (> 150 s
    before); --max-runs moves the bound, and a matrix within it is validated as before."""
    from btms_hil.campaign import MAX_RUNS, load_campaign

    values = ", ".join(str(20 + k) for k in range(10))
    matrix = "".join(f"  {key}: [{values}]\n" for key in (
        "plant.initial_temp_c", "plant.cabin_temp_c", "duration_s", "controller.on_temp_c"))
    camp = tmp_path / "c.yaml"
    camp.write_text(f"base: {_good(tmp_path)}\nmatrix:\n{matrix}  rig.realtime_factor: [{values}]\n"
                    f"  plant.initial_soc: [{', '.join(f'0.{50 + k}' for k in range(10))}]\n")
    _one_line_exit_2(_btms("campaign", str(camp), "--out", str(tmp_path / "out")),
                     f"{camp}: matrix: 10 x 10 x 10 x 10 x 10 x 10 = 1000000 runs (allowed: at most {MAX_RUNS}")
    small = tmp_path / "s.yaml"
    small.write_text(f"base: {_good(tmp_path)}\nmatrix: {{duration_s: [2, 3, 4]}}\n")
    with pytest.raises(ConfigError, match="3 runs"):
        load_campaign(small, max_runs=2)
    assert len(load_campaign(small, max_runs=3).runs) == 3
    assert not (tmp_path / "out").exists()


def test_force_refuses_a_folder_whose_run_is_alive_and_takes_a_stale_one(tmp_path):
    """A run folder holds LOCK with its PID while the run goes; --force deletes only a folder whose
    run is over (or whose process is gone: a stale lock)."""
    p = _good(tmp_path)
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        run = tmp_path / "run"
        run.mkdir()
        (run / "INCOMPLETE").write_text("started; the run has not completed\n")
        (run / "LOCK").write_text(f"{live.pid}\n")
        _one_line_exit_2(_btms("mil", str(p), "--out", str(run), "--force", "--quiet"),
                         f"LOCK: a run (PID {live.pid}) is still writing here")
        assert (run / "INCOMPLETE").exists() and not (run / "timeseries.csv").exists()
    finally:
        live.kill()
        live.wait()
    r = _btms("mil", str(p), "--out", str(run), "--force", "--quiet")       # the PID is gone: stale
    assert r.returncode == 0, r.stderr
    assert (run / "timeseries.csv").exists() and not (run / "LOCK").exists() and not (run / "INCOMPLETE").exists()


def test_identify_and_calibrate_write_run_folders_and_never_overwrite(tmp_path):
    """identify's default is a new run folder; an existing one is refused without --force (before
    minutes of work); calibrate refuses the same and leaves the packaged set alone."""
    from plant_sim.parameter_sets import parameter_set_path

    packaged = parameter_set_path("thesis")
    before = packaged.read_bytes()
    old = tmp_path / "old"
    old.mkdir()
    (old / "summary.txt").write_text("a previous run\n")
    for command in ("identify", "calibrate"):
        _one_line_exit_2(_btms(command, "--out", str(old)), f"{old}: run folder exists (allowed: a new folder, "
                                                            f"or --force")
    assert (old / "summary.txt").read_text() == "a previous run\n" and packaged.read_bytes() == before
    r = _btms("calibrate", "--help")
    assert "--update-packaged" in r.stdout and r.returncode == 0


def test_a_lock_whose_pid_now_names_another_process_is_stale(tmp_path):
    """LOCK records the PID and the process's start time: a PID the kernel reused for another
    process (same number, other start) does not hold the folder."""
    from btms_hil.runfolder import LOCK, RunFolder, _start_ticks

    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        run = tmp_path / "run"
        run.mkdir()
        (run / "run.json").write_text("{}\n")
        (run / LOCK).write_text(f"{live.pid} {_start_ticks(live.pid)}\n")
        with pytest.raises(ConfigError, match=f"a run \\(PID {live.pid}\\) is still writing here"):
            RunFolder(run, force=True)
        (run / LOCK).write_text(f"{live.pid} {int(_start_ticks(live.pid)) + 1}\n")
        RunFolder(run, force=True)                      # accepted: that PID is another process now
    finally:
        live.kill()
        live.wait()


MORE_COMMANDS = {   # the commands that take a scenario inside another file or option
    "sweep": lambda p, out, tmp: ["sweep", "--base", str(p), "--out", str(out)],
    "campaign": lambda p, out, tmp: ["campaign", str(_wrap(tmp / "c.yaml",
                                                           f"base: {p}\nmatrix: {{duration_s: [1]}}\n")),
                                     "--out", str(out)],
    "test": lambda p, out, tmp: ["test", str(_wrap(tmp / "case.yaml", f"name: c\nscenario: {p}\n")), "--out", str(out)],
    "export-fmu": lambda p, out, tmp: ["export-fmu", str(p), str(out / "plant.fmu")],
}


def _wrap(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.mark.parametrize("key", ["alias_bomb", "bus_log_escapes"])
@pytest.mark.parametrize("command", sorted(MORE_COMMANDS))
def test_commands_that_take_a_scenario_indirectly_stop_it_at_the_door(tmp_path, key, command):
    p = _write(tmp_path, key)
    out = tmp_path / "out"
    _one_line_exit_2(_btms(*MORE_COMMANDS[command](p, out, tmp_path)), p.name, CORPUS[key][1].split(": ", 1)[-1])
    assert not out.exists()
