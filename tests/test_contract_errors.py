"""A user's bad input reaches no ValueError (issue 17): the raise sites a scenario, an option, the
environment or a recording could reach are BtmsErrors, so every command stops them at the door --
exit 2, one line naming the file and key, nothing written.  Each case below ended in a traceback
before (a ValueError / RuntimeError from the plant or the identification), two of them after the
run folder had been created."""
from __future__ import annotations

import pytest

from btms_hil import cli

GOOD_PHEV = "name: ok\ncycle: udds\nduration_s: 5\ncontroller: {type: rule_based}\n"


def _btms(capsys, *argv) -> tuple[int, list[str]]:
    code = cli.main(list(argv))
    return code, capsys.readouterr().err.strip().splitlines()


@pytest.mark.parametrize("plant, env, needle", [
    ("{model: autonomie, kernel: c}", None, "plant: kernel: 'c' covers the high_fidelity model only "
                                            "(model is autonomie; allowed: auto, python)"),
    ("{}", "fortran", "$BTMS_PLANT_KERNEL: 'fortran' is not allowed (allowed: auto, c, python)"),
    ("{model: autonomie}", "c", "covers the high_fidelity model only (model is autonomie, by $BTMS_PLANT_KERNEL"),
])
def test_a_plant_kernel_the_plant_cannot_run_is_one_line_before_the_run(tmp_path, capsys, monkeypatch,
                                                                         plant, env, needle):
    if env is None:
        monkeypatch.delenv("BTMS_PLANT_KERNEL", raising=False)
    else:
        monkeypatch.setenv("BTMS_PLANT_KERNEL", env)
    scn = tmp_path / "s.yaml"
    scn.write_text(GOOD_PHEV + f"plant: {plant}\n")
    out = tmp_path / "out"
    code, err = _btms(capsys, "mil", str(scn), "--out", str(out), "--quiet")
    assert code == 2 and len(err) == 1 and needle in err[0], err
    assert str(scn) in err[0] or env is not None
    assert not out.exists()


def test_an_ev_without_a_tempering_actuator_is_refused_by_the_schema(tmp_path, capsys):
    scn = tmp_path / "ev.yaml"                     # 0 W reached EvThermalParams' ValueError before
    scn.write_text("name: ev\nplatform: ev\ncycle: udds\nduration_s: 5\nplant: {model: ev, tempering_max_w: 0}\n"
                   "controller: {type: ev_pid}\n")
    out = tmp_path / "out"
    code, err = _btms(capsys, "mil", str(scn), "--out", str(out), "--quiet")
    assert code == 2 and len(err) == 1, err
    assert f"{scn}: plant.tempering_max_w: 0.0 is out of range (allowed: 0.0 < value <= 20000.0)" in err[0]
    assert not out.exists()


def test_a_recording_at_zero_degc_is_refused_before_the_run_folder(tmp_path, capsys):
    rec = tmp_path / "rec.csv"      # eq. 3.22 divides by T in degC: its ValueError came after the run folder
    rec.write_text("time_s,current_a,velocity_mps,inlet_temp_c,module_temp_c\n"
                   + "".join(f"{t},10,24,-5,{0.0 if t == 3 else 1.0 + 0.01 * t}\n" for t in range(10)))
    out = tmp_path / "out"
    code, err = _btms(capsys, "identify", "--from", str(rec), "--out", str(out))
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith(f"btms: {rec}: recording module_temp_c reads exactly 0 degC") and "allowed:" in err[0]
    assert not out.exists()


@pytest.mark.parametrize("fit, needle", [
    ("", "--fit: no cycle given (allowed: comma-separated cycle names or CSV paths)"),
    ("SHORT", "feature rows (allowed: equal lengths, >= 9 samples: a fit cycle of that many seconds)"),
])
def test_identify_load_without_enough_trip_is_one_line(tmp_path, capsys, fit, needle):
    short = tmp_path / "short.csv"                 # a 6 s cycle: fewer samples than the fit has unknowns
    short.write_text("time_s,speed_mps\n" + "".join(f"{t},{2.0 * t}\n" for t in range(6)))
    out = tmp_path / "out" / "load_model.yaml"
    code, err = _btms(capsys, "identify-load", "--fit", fit.replace("SHORT", str(short)), "--validate", "udds",
                      "--out", str(out))
    assert code == 2 and len(err) == 1 and needle in err[0], err
    assert not out.parent.exists()
