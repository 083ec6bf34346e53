"""Scenario files: validated on load, errors name the file, the key and the allowed range."""
import subprocess
import sys
from pathlib import Path

import pytest
from _shared import budget

from btms_hil.scenario import load_scenario, packaged_scenarios
from btms_schema import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def _write(tmp_path, text, name="s.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_packaged_scenarios_load():
    paths = packaged_scenarios()
    assert len(paths) >= 3
    for p in paths:
        scn = load_scenario(p)
        assert scn.source == str(p)


@pytest.mark.parametrize("text, key, needle", [
    ("plant: {cabin_temp_c: 99}\n", "plant.cabin_temp_c", "-30.0 .. 50.0"),
    ("plant: {cabin_tmp_c: 25}\n", "plant.cabin_tmp_c", "did you mean 'cabin_temp_c'"),
    ("plant: {step_s: fast}\n", "plant.step_s", "expected a number"),
    ("plant: {model: spice}\n", "plant.model", "high_fidelity | autonomie | ev"),
    ("rig: {realtime_factor: 0}\n", "rig.realtime_factor", "0.1 .. 1000.0"),
    ("rig: {interface: carrier_pigeon}\n", "rig", "not a python-can interface"),
    ("colour: blue\n", "colour", "unknown key"),
    ("plant: {initial_soc: 0.95}\n", "plant", "0.2 .. 0.9"),
    ("plant: {safe_fan_mps: 50, fan_max_mps: 24}\n", "plant", "exceeds fan_max_mps"),
])
def test_bad_values_name_file_key_and_range(tmp_path, text, key, needle):
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_scenario(p)
    msg = str(exc.value)
    assert str(p) in msg and key in msg and needle in msg


def test_bad_yaml_and_missing_file(tmp_path):
    p = _write(tmp_path, "plant: {cabin_temp_c: [}\n")
    with pytest.raises(ConfigError, match=r"s\.yaml.*line 1.*not valid YAML"):
        load_scenario(p)
    with pytest.raises(ConfigError, match="cannot read"):
        load_scenario(tmp_path / "nope.yaml")


def test_cli_reports_bad_scenario_in_one_line_exit_2(tmp_path):
    p = _write(tmp_path, "plant: {cabin_temp_c: 99}\n")
    r = subprocess.run([sys.executable, "-m", "btms_hil.cli", "mil", str(p), "--quiet"],
                       capture_output=True, text=True, cwd=ROOT, timeout=budget(120))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "plant.cabin_temp_c" in lines[0] and "out of range" in lines[0]
