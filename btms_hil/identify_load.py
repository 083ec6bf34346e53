"""``btms identify-load``: fit the ECU's load model (ecu_ctrl/load_model.py) to the plant's record.

    btms identify-load [--parameters thesis] [--fit udds,hwfet] [--validate us06] [--out FILE]

The record is the plant's own 1 Hz trip (speed, grade, cell current) of each fit cycle, run with
the parameter set on a default PHEV plant; acceleration comes from the speed (central
differences), as the ECU derives it from the horizon.  The fit is ``fit_load_model``
(linear least squares); the file gets the coefficients and their provenance (this command and
its arguments, the fit and validation errors).  Default output: the packaged
``ecu_ctrl/data/load_model_<parameters>.yaml`` that ``controller.preview: bus`` reads.
"""
from __future__ import annotations

import shlex
import sys

import numpy as np

from btms_schema import ConfigError
from dbc.node_runtime import ArgumentParser
from ecu_ctrl.load_model import LOAD_MODEL_DIR, LoadModel, acceleration_mps2, fit_load_model

from .runfolder import check_new_file, check_writable, default_run_dir

DEFAULT_FIT = ("udds", "hwfet")
DEFAULT_VALIDATE = ("us06",)


def plant_record(cycle: str, parameters: str = "thesis", initial_soc: float = 0.85):
    """(time_s, speed_mps, accel_mps2, grade, current_a) of the plant's trip on ``cycle``."""
    from plant_sim.config import PlantConfig
    from plant_sim.drive_cycles import scenario_cycle
    from plant_sim.plant import build_plant

    tp = build_plant(PlantConfig(parameters=parameters, initial_soc=initial_soc), scenario_cycle(cycle)).trip_profile
    t, v = np.asarray(tp.time_s, float), np.asarray(tp.speed_mps, float)
    return t, v, acceleration_mps2(t, v), np.tan(np.asarray(tp.grade_rad, float)), np.asarray(tp.current_a, float)


def current_error(model: LoadModel, cycle: str, parameters: str = "thesis") -> dict:
    """The model's cell current against the plant's on a cycle: RMS error per 1 s sample."""
    t, v, a, g, i = plant_record(cycle, parameters)
    err = model.current_a(v, a, g) - i
    return {"cycle": cycle, "rms_error_a": round(float(np.sqrt(np.mean(err ** 2))), 3),
            "rms_current_a": round(float(np.sqrt(np.mean(i ** 2))), 3),
            "rms_model_a": round(float(np.sqrt(np.mean(model.current_a(v, a, g) ** 2))), 3)}


def identify(parameters: str, fit_cycles, validate_cycles, command: str) -> tuple[LoadModel, dict]:
    recs = [plant_record(c, parameters) for c in fit_cycles]
    _, v, a, g, i = (np.concatenate(z) for z in zip(*recs))
    fit = fit_load_model(v, a, g, i, provenance={})
    report = {"command": command, "parameters": parameters, "fit_cycles": list(fit_cycles),
              "fit_rms_error_a": round(fit.rms_error_a, 3), "fit_rms_current_a": round(fit.rms_data_a, 3),
              **fit.model.provenance}
    model = LoadModel(fit.model.theta_pos, fit.model.theta_neg, fit.model.p_aux_w, fit.model.ocv_v,
                      fit.model.r_ohm, fit.model.i_min_a, fit.model.i_max_a, provenance=report)
    report["validation"] = [current_error(model, c, parameters) for c in validate_cycles]
    return model, report


def main(argv=None, prog: str = "btms identify-load") -> int:
    ap = ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    ap.add_argument("--parameters", default="thesis", help="plant parameter set (default thesis)")
    ap.add_argument("--fit", default=",".join(DEFAULT_FIT), help="cycles to fit on (comma-separated)")
    ap.add_argument("--validate", default=",".join(DEFAULT_VALIDATE), help="cycles to validate on (not fitted)")
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--out", help="output YAML (default: runs/<time>_identify-load/load_model_<parameters>.yaml)")
    where.add_argument("--update-packaged", action="store_true",
                       help="rewrite the packaged ecu_ctrl/data/load_model_<parameters>.yaml itself")
    ap.add_argument("--force", action="store_true", help="replace an existing --out file")
    args = ap.parse_args(argv)
    name = f"load_model_{args.parameters}.yaml"
    out = (LOAD_MODEL_DIR / name if args.update_packaged
           else check_new_file(args.out, force=args.force) if args.out else default_run_dir("identify-load") / name)
    check_writable(out)
    fit_cycles = [c for c in args.fit.split(",") if c]
    val_cycles = [c for c in args.validate.split(",") if c]
    if not fit_cycles:
        raise ConfigError("--fit: no cycle given (allowed: comma-separated cycle names or CSV paths)")
    overlap = sorted(set(fit_cycles) & set(val_cycles))
    if overlap:
        raise ConfigError(f"--validate: {overlap} are also fitted (allowed: cycles not in --fit)")
    command = "btms identify-load " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[2:]))
    model, report = identify(args.parameters, fit_cycles, val_cycles, command.strip())
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    print(f"{prog}: fit on {','.join(fit_cycles)}: RMS error {report['fit_rms_error_a']:.2f} A of "
          f"{report['fit_rms_current_a']:.2f} A RMS")
    for r in report["validation"]:
        print(f"{prog}: validation on {r['cycle']}: RMS error {r['rms_error_a']:.2f} A of {r['rms_current_a']:.2f} A "
              f"RMS (model {r['rms_model_a']:.2f} A)")
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
