"""Identify the ECU's control-oriented model against the high-fidelity plant (thesis 3.1.5).

1. Record: the high-fidelity plant is driven over the concatenated UDDS + FTP-75 + US06
   load currents with a fan-velocity excitation that covers [0, V_max] (random levels
   held 60-300 s), sampled at 1 s: time_s, current_a, velocity_mps, inlet_temp_c,
   module_temp_c -> ``identification_data.csv``.  That file is all the ECU side sees
   (``ecu_ctrl.identification`` reads recorded runs; it never imports the plant).
2. Fit eq. 3.19 by least squares of eq. 3.20 (three parameters and the exponent m; and the
   five-parameter variant with the fan-off branch).  m is fitted by default because our
   plant's conductance is forced convection in parallel with the fan-off path, which no
   single Zukauskas exponent describes (``--fixed-m`` keeps m = 0.6).
3. Validate per cycle (FTP-75, UDDS, US06, each with its own excitation): relative
   error of eq. 3.22, printed next to the thesis's 0.474 %, 0.776 %, 1.56 %.
4. Write the fitted parameters to a YAML file the ECU loads (scenario key
   ``control_model``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from plant_sim.config import PlantConfig
from plant_sim.drive_cycles import DriveCycle
from plant_sim.plant import PhevPlant

THESIS_ERROR_PCT = {"ftp75": 0.474, "udds": 0.776, "us06": 1.56}
COLUMNS = ("time_s", "current_a", "velocity_mps", "inlet_temp_c", "module_temp_c")


def concatenate(cycles: list[DriveCycle], name: str) -> DriveCycle:
    """Cycles back to back with continuous time (each starts and ends at standstill)."""
    t, v, g, k = [], [], [], []
    offset = 0.0
    for c in cycles:
        t.append(c.time_s + offset)
        v.append(c.speed_mps)
        g.append(c.grade_rad)
        k.append(c.key_off)
        offset = t[-1][-1] + 1.0
    return DriveCycle(name, np.concatenate(t), np.concatenate(v), np.concatenate(g), np.concatenate(k),
                      source="concatenated: " + " + ".join(c.name for c in cycles))


def fan_excitation(n: int, v_max_mps: float, seed: int, p_off: float = 0.15) -> np.ndarray:
    """Piecewise-constant random fan velocities (1 Hz) covering [0, v_max]: levels uniform in
    [1, v_max] (log-spaced emphasis on low speeds, where h changes fastest), off with p_off."""
    rng = np.random.default_rng(seed)
    out = np.empty(n)
    k = 0
    while k < n:
        hold = int(rng.integers(60, 301))
        level = 0.0 if rng.random() < p_off else float(np.exp(rng.uniform(np.log(1.0), np.log(v_max_mps))))
        out[k:k + hold] = level
        k += hold
    return out


def record(cycle: DriveCycle, velocity_mps: np.ndarray, plant_cfg: PlantConfig) -> dict[str, np.ndarray]:
    """Drive the high-fidelity plant open loop with the given fan profile; 1 s samples."""
    plant = PhevPlant(plant_cfg, cycle)
    n = int(plant.duration_s)
    out = {c: np.empty(n) for c in COLUMNS}
    for k in range(n):
        m = plant.measurement()
        out["time_s"][k] = m.time_s
        out["current_a"][k] = m.current_a
        out["velocity_mps"][k] = velocity_mps[k]
        out["inlet_temp_c"][k] = m.inlet_temp_c
        out["module_temp_c"][k] = m.module_temp_c
        plant.step(1.0, velocity_mps[k])
    return out


def write_csv(data: dict[str, np.ndarray], path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, np.column_stack([data[c] for c in COLUMNS]), delimiter=",",
               header=",".join(COLUMNS), comments="", fmt="%.6g")
    return path


def run_identification(out_dir: Path, v_max_mps: float = 24.0, plant_cfg: PlantConfig | None = None,
                       seed: int = 1, fit_m: bool = True, verbose: bool = True) -> dict:
    """Steps 1-4 above; returns the parameters and the per-cycle errors."""
    from ecu_ctrl import identification as ident

    cfg = plant_cfg or PlantConfig(initial_soc=0.85)
    out_dir.mkdir(parents=True, exist_ok=True)
    train_cycle = concatenate([DriveCycle.load(c) for c in ("udds", "ftp75", "us06")], "udds+ftp75+us06")
    train = record(train_cycle, fan_excitation(len(train_cycle), v_max_mps, seed), cfg)
    train_csv = write_csv(train, out_dir / "identification_data.csv")
    fits = {}
    for variant in ("three", "five"):
        fits[variant] = ident.fit_from_csv(train_csv, variant=variant, fit_m=fit_m)
    rows = []
    for i, name in enumerate(("ftp75", "udds", "us06")):
        cyc = DriveCycle.load(name)
        val = record(cyc, fan_excitation(len(cyc), v_max_mps, seed + 100 + i), cfg)
        val_csv = write_csv(val, out_dir / f"validation_{name}.csv")
        errs = {v: ident.validation_error_pct(fits[v], val_csv) for v in fits}
        rows.append((name, errs["three"], errs["five"], THESIS_ERROR_PCT[name]))
    fits["three"].save(out_dir / "control_model.yaml")
    fits["five"].save(out_dir / "control_model_5p.yaml")
    table = ["cycle    3-param err %  5-param err %  thesis (3-param) %",
             "-------  -------------  -------------  ------------------"]
    table += [f"{n:<7}  {e3:13.3f}  {e5:13.3f}  {th:18.3f}" for n, e3, e5, th in rows]
    text = "\n".join(table)
    (out_dir / "identification.txt").write_text(
        text + "\n\nthree-parameter fit: " + repr(fits["three"]) + "\nfive-parameter fit:  " + repr(fits["five"]) + "\n")
    if verbose:
        print(text)
        print(f"\nthree-parameter fit: {fits['three']}\nfive-parameter fit:  {fits['five']}")
        print(f"wrote {out_dir}/control_model.yaml (ECU: scenario key control_model)")
    return {"params": fits, "errors": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="btms identify", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/identification", help="output folder")
    ap.add_argument("--v-max", type=float, default=24.0, help="excitation range of the fan (m/s)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--fixed-m", action="store_true",
                    help="keep the exponent m at 0.6 (Zukauskas, Re 1e3-2e5) instead of fitting it")
    args = ap.parse_args(argv)
    run_identification(Path(args.out), args.v_max, seed=args.seed, fit_m=not args.fixed_m)
    return 0


if __name__ == "__main__":
    sys.exit(main())
