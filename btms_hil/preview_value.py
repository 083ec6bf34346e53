"""The value of the NMPC's preview: one scenario run in MIL with each preview source.

    python -m btms_hil.preview_value SCENARIO [--modes perfect,bus,persistence] [--out DIR]

Per mode (``controller.preview``; ``bus_last``: the bus preview with ``continuation: last``; the
diagnostic ``bus_oracle``: see HorizonOracle): peak
module temperature, time above the limit (40 degC), fan effort (integral V^2 dt), closed-loop
cost, samples flagged ``preview_outside``, and the first preview sample's error against the
plant's current over that sample (RMS over the run; the preview's own definition: the RMS
current of the sample) and of the whole window's RMS against the plant's RMS over the same N_p
samples (the heat the horizon sees).  Writes preview_value.csv, preview_value.json (with the
command) and preview_value.png to ``--out``; prints the table.
"""
from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import numpy as np

from dbc.node_runtime import ArgumentParser
from ecu_ctrl.load_model import interval_rms

from .mil import run_mil
from .scenario import load_scenario

COLUMNS = ("mode", "peak_temp_c", "time_above_limit_s", "fan_effort_m2ps", "closed_loop_cost",
           "preview_outside_samples", "preview_error_rms_a", "window_error_rms_a", "wall_s")


class HorizonOracle:
    """Diagnostic mode ``bus_oracle``: the bus preview's horizon coverage and continuation, but the
    plant's true current inside the covered part (the perfect preview there).  Against ``bus`` it
    measures what the horizon's content costs (invisible stops, 100 m acceleration resolution,
    load-model error); against ``perfect`` what the horizon's length costs."""

    def __init__(self, bus, perfect):
        self.bus, self.perfect = bus, perfect
        self.trip_messages, self.outside_note = bus.trip_messages, bus.outside_note

    def __getattr__(self, name):                   # outside, outside_from, covered_s, frames
        return getattr(self.bus, name)

    def reset(self):
        self.bus.reset()

    def on_frame(self, name, values):
        self.bus.on_frame(name, values)

    def observe(self, time_s, current_a=None, traction_power_w=None):
        self.bus.observe(time_s, current_a, traction_power_w)

    def window(self, time_s, n, sample_s):
        from ecu_ctrl.controller import Preview

        self.bus.window(time_s, n, sample_s)
        true = self.perfect.window(time_s, n, sample_s).current_a
        k = self.bus.outside_from
        cur = true.copy()
        if 0 < k < n:
            cur[k:] = np.sqrt(np.mean(true[:k] ** 2))
        elif k == 0 and n:
            cur[:] = self.bus.window(time_s, n, sample_s).current_a
        return Preview(current_a=cur, traction_power_w=np.zeros(n))


def _oracle_controller(scn, tp):
    from ecu_ctrl.registry import build_controller

    from .mil import trip_preview

    spec = load_spec_with_preview(scn, "bus")
    ctrl = build_controller(spec, scn.control_model_params)
    ctrl.preview_provider = HorizonOracle(ctrl.preview_provider, trip_preview(tp))
    return ctrl


def load_spec_with_preview(scn, mode):
    return scn.replace(controller=dict(scn.controller, preview=mode)).controller_spec


def measure(scn, modes, records: dict | None = None) -> list[dict]:
    """One MIL run per mode; ``records`` (if given) gets mode -> (RunRecord, true window RMS)."""
    rows = []
    from plant_sim.plant import build_plant

    tp = build_plant(scn.plant, scn.drive_cycle(), scn.base_dir).trip_profile
    for mode in modes:
        if mode == "bus_oracle":
            res = run_mil(scn.replace(controller=dict(scn.controller, preview="bus")), progress=False,
                          label=f"{scn.name} preview {mode}", controller=_oracle_controller(scn, tp))
        else:
            preview = {"mode": "bus", "continuation": "last"} if mode == "bus_last" else mode
            res = run_mil(scn.replace(controller=dict(scn.controller, preview=preview)), progress=False,
                          label=f"{scn.name} preview {mode}")
        rec, s = res.record, res.summary
        t = rec.column("time_s")
        sample_s = float(scn.controller_spec.sample_s)
        true_rms = interval_rms(tp.time_s, tp.current_a, np.append(t, t[-1] + sample_s))
        err = rec.column("preview_current_a") - true_rms
        n_p = int(getattr(scn.controller_spec.settings, "horizon", 1))
        win_true = interval_rms(tp.time_s, tp.current_a, np.stack([t, t + n_p * sample_s])[:, :].T.ravel())[::2]
        win_err = rec.column("preview_window_rms_a") - win_true
        if records is not None:
            records[mode] = (rec, win_true)
        rows.append({"mode": mode, "peak_temp_c": round(s["peak_temp_c"], 3),
                     "time_above_limit_s": round(s["time_above_limit_s"], 1),
                     "fan_effort_m2ps": round(s["fan_effort_m2ps"], 0),
                     "closed_loop_cost": round(s["closed_loop_cost"], 1),
                     "preview_outside_samples": int(np.nansum(rec.column("preview_outside"))),
                     "preview_error_rms_a": round(float(np.sqrt(np.nanmean(err ** 2))), 2),
                     "window_error_rms_a": round(float(np.sqrt(np.nanmean(win_err ** 2))), 2),
                     "wall_s": round(res.wall_s, 1)})
    return rows


def plot(records: dict, limit_c: float, path: Path) -> Path:
    """Module temperature, fan velocity and the preview window's RMS current per mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for mode, (rec, _) in records.items():
        t = rec.column("time_s")
        ax[0].plot(t, rec.column("module_temp_c"), lw=1, label=mode)
        ax[1].plot(t, rec.column("fan_velocity_mps"), lw=0.8, label=mode)
        ax[2].plot(t, rec.column("preview_window_rms_a"), lw=0.8, label=f"{mode} preview")
    rec, win_true = next(iter(records.values()))
    ax[2].plot(rec.column("time_s"), win_true, "k", lw=0.8, label="plant (true)")
    ax[0].axhline(limit_c, color="r", ls=":", lw=0.8)
    ax[0].set_ylabel("module temp [degC]")
    ax[1].set_ylabel("fan [m/s]")
    ax[2].set_ylabel("window RMS current [A]")
    ax[2].set_xlabel("time [s]")
    for a in ax:
        a.legend(loc="upper right", fontsize=7)
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None, prog: str = "python -m btms_hil.preview_value") -> int:
    ap = ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    ap.add_argument("scenario", help="scenario YAML file or packaged name (an NMPC controller)")
    ap.add_argument("--modes", default="perfect,bus,persistence", help="preview modes, comma-separated")
    ap.add_argument("--out", help="folder for preview_value.csv/.json")
    args = ap.parse_args(argv)
    scn = load_scenario(args.scenario)
    records: dict = {}
    rows = measure(scn, [m for m in args.modes.split(",") if m], records)
    print(" | ".join(COLUMNS))
    for r in rows:
        print(" | ".join(str(r[c]) for c in COLUMNS))
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        with (out / "preview_value.csv").open("w") as fh:
            fh.write(",".join(COLUMNS) + "\n")
            for r in rows:
                fh.write(",".join(str(r[c]) for c in COLUMNS) + "\n")
        cmd = "python -m btms_hil.preview_value " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
        plot(records, scn.score().temp_max_c, out / "preview_value.png")
        (out / "preview_value.json").write_text(json.dumps({"command": cmd, "scenario": args.scenario,
                                                            "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
