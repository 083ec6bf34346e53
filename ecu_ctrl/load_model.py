"""The ECU's load model: from the trip's speed, acceleration and grade to the cell current.

The thesis's ECU is *given* the load-current prediction over its horizon (section 4.2.3); the
rig's ECU can instead derive it from the trip information on the vehicle bus (TRIP_PREVIEW,
TRIP_HORIZON: speed and grade ahead) with this model -- control-oriented and identified, not
the plant's powertrain:

* battery power per cell from a road-load regression with a positive/negative split (traction
  and regenerative braking have different efficiencies and the brake blending cuts regen)::

      phi = [v, v^3, a*v, g*grade*v]            (a = dv/dt, grade = rise/run)
      P_w = phi . theta_pos                     (the sign decides traction or braking)
      P   = phi . theta_pos + p_aux_w           if P_w > 0
            phi . theta_neg + p_aux_w           otherwise

  theta ~ [rolling resistance force, 1/2 rho cd A, equivalent mass, mass] divided by the
  efficiency and the number of cells, all fitted, none taken from the plant;
* cell current through a lumped cell, P = Voc*I - R*I^2, I = (Voc - sqrt(Voc^2 - 4 R P)) / (2 R)
  with constant Voc and R (nominal datasheet-level values; the fit absorbs the scale), clipped to
  [i_min_a, i_max_a], the extremes seen in the recording: a PHEV's energy management caps the
  battery's share (the engine takes the rest), which a road load cannot know.  Samples at those
  limits are left out of the regression.

Scope: a charge-depleting PHEV (or an EV).  Once a PHEV's energy management is in charge
sustaining, the current follows the engine strategy and SOC, not the road load (on
calgary_vancouver from ~930 s, where the engine starts charging); the model then over-predicts.
When the recording has no grade (|grade| < 0.1 % throughout) the grade coefficient is not
identifiable and is tied to the inertial one (m_eff ~ m, both multiply a force of the vehicle's
mass).  The packaged fit (udds, hwfet) has no grade, so its grade term is that tie, not validated
against the plant: on calgary_vancouver the battery is depleted before the first grade.

The coefficients are fitted by linear least squares (:func:`fit_load_model`, pure)
from a recorded run (speed, grade, cell current), by ``btms identify-load``, and live in a
packaged YAML file per parameter set (``ecu_ctrl/data/load_model_<set>.yaml``) with their
provenance.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import yaml

from btms_schema import ConfigError

G_MPS2 = 9.81
N_FEATURES = 4
FEATURES = ("v", "v3", "a_v", "g_grade_v")
LOAD_MODEL_DIR = Path(__file__).resolve().parent / "data"


def features(speed_mps, accel_mps2, grade) -> np.ndarray:
    """The regression's features (n x 4): v, v^3, a*v, g*grade*v (grade as rise/run)."""
    v = np.asarray(speed_mps, dtype=float)
    a = np.asarray(accel_mps2, dtype=float)
    g = np.asarray(grade, dtype=float)
    return np.stack(np.broadcast_arrays(v, v ** 3, a * v, G_MPS2 * g * v), axis=-1)


def acceleration_mps2(time_s, speed_mps) -> np.ndarray:
    """dv/dt of a sampled speed profile (central differences, one-sided at the ends)."""
    t, v = np.asarray(time_s, dtype=float), np.asarray(speed_mps, dtype=float)
    return np.gradient(v, t) if v.size > 1 else np.zeros_like(v)


@dataclass(frozen=True)
class LoadModel:
    """Road-load power regression mapped to cell current (module doc).  Units: theta_* in W per
    cell per feature unit, p_aux_w in W per cell, ocv_v in V, r_ohm in ohm (one cell)."""

    theta_pos: tuple[float, ...] = (0.0,) * N_FEATURES
    theta_neg: tuple[float, ...] = (0.0,) * N_FEATURES
    p_aux_w: float = 0.0
    ocv_v: float = 3.7
    r_ohm: float = 2.5e-3
    i_min_a: float = -math.inf
    i_max_a: float = math.inf
    provenance: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        for name in ("theta_pos", "theta_neg"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != N_FEATURES or not all(math.isfinite(x) for x in v):
                raise ConfigError(f"{name}: needs {N_FEATURES} finite values ({', '.join(FEATURES)})")
            object.__setattr__(self, name, v)
        if not (math.isfinite(self.ocv_v) and self.ocv_v > 0 and math.isfinite(self.r_ohm) and self.r_ohm > 0):
            raise ConfigError(f"ocv_v = {self.ocv_v}, r_ohm = {self.r_ohm}: both must be > 0")

    # -- prediction
    def cell_power_w(self, speed_mps, accel_mps2, grade) -> np.ndarray:
        """Battery power per cell (W, discharge positive)."""
        x = features(speed_mps, accel_mps2, grade)
        p_w = x @ np.asarray(self.theta_pos)
        return np.where(p_w > 0, p_w, x @ np.asarray(self.theta_neg)) + self.p_aux_w

    def current_from_power(self, power_w) -> np.ndarray:
        """Cell current of a cell power through the lumped Voc/R (saturates at the maximum
        power point Voc^2 / 4R, which a road load never reaches)."""
        p = np.minimum(np.asarray(power_w, dtype=float), self.ocv_v ** 2 / (4.0 * self.r_ohm))
        i = (self.ocv_v - np.sqrt(self.ocv_v ** 2 - 4.0 * self.r_ohm * p)) / (2.0 * self.r_ohm)
        return np.clip(i, self.i_min_a, self.i_max_a)

    def power_from_current(self, current_a) -> np.ndarray:
        i = np.asarray(current_a, dtype=float)
        return self.ocv_v * i - self.r_ohm * i * i

    def current_a(self, speed_mps, accel_mps2, grade) -> np.ndarray:
        """Cell current (A, discharge positive)."""
        return self.current_from_power(self.cell_power_w(speed_mps, accel_mps2, grade))

    # -- file
    def to_mapping(self) -> dict:
        d = asdict(self)
        d["theta_pos"], d["theta_neg"] = list(self.theta_pos), list(self.theta_neg)
        return {"load_model": {k: v for k, v in d.items() if k != "provenance"}, "provenance": self.provenance}

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        head = ("# ECU load model (ecu_ctrl/load_model.py): cell current from speed, acceleration and grade.\n"
                "# features: " + ", ".join(FEATURES) + "; theta in W per cell; generated, do not edit by hand.\n")
        path.write_text(head + yaml.safe_dump(self.to_mapping(), sort_keys=False), encoding="utf-8")
        return path

    @classmethod
    def load(cls, path: str | Path) -> "LoadModel":
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read the load model ({exc.strerror or exc})") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
        if not isinstance(data, dict) or not isinstance(data.get("load_model"), dict):
            raise ConfigError(f"{path}: load_model: missing (allowed: a mapping with theta_pos, theta_neg, "
                              f"p_aux_w, ocv_v, r_ohm)")
        m = data["load_model"]
        allowed = {"theta_pos", "theta_neg", "p_aux_w", "ocv_v", "r_ohm", "i_min_a", "i_max_a"}
        bad = sorted(set(m) - allowed)
        if bad:
            raise ConfigError(f"{path}: load_model: unknown key(s) {bad} (allowed: {', '.join(sorted(allowed))})")
        try:
            return cls(**m, provenance=dict(data.get("provenance") or {}))
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{path}: load_model: {exc}") from None


def load_model_path(name: str) -> Path:
    """A packaged load model (``ecu_ctrl/data/load_model_<parameter set>.yaml``) by its name."""
    path = LOAD_MODEL_DIR / f"{name}.yaml"
    if not name.startswith("load_model_") or "/" in name or not path.is_file():
        known = sorted(p.stem for p in LOAD_MODEL_DIR.glob("load_model_*.yaml"))
        raise ConfigError(f"load_model: {name[:40]!r} is not a packaged load model "
                          f"(allowed: {' | '.join(known) or 'none'}; fit one with btms identify-load)")
    return path


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else math.nan


@dataclass(frozen=True)
class LoadFit:
    """A fitted load model and how well it reproduces its own data."""

    model: LoadModel
    rms_error_a: float          # cell current, model - data, over the fit's samples
    rms_data_a: float           # RMS of the data's current (the scale of the error)
    n_samples: int
    n_traction: int             # samples classed as traction (P_w > 0) in the last pass


def fit_load_model(speed_mps, accel_mps2, grade, current_a, *, ocv_v: float = 3.7, r_ohm: float = 2.5e-3,
                   passes: int = 5, limit_margin: float = 0.01, provenance: dict | None = None) -> LoadFit:
    """Least-squares fit of the load model (module doc) to a recording.

    The measured current is turned into cell power through the lumped cell (P = Voc I - R I^2),
    so the regression is linear.  Pass 1 fits one coefficient set to all samples and classifies
    them as traction (predicted P_w > 0) or braking; every later pass fits the traction and
    braking sets and the auxiliary power together on that split and re-classifies with the new
    traction set, until the split no longer changes (at most ``passes``).  The current limits
    are the recording's extremes; samples within ``limit_margin`` of the current range from
    either limit are not fitted (they show the limit, not the road load).  Without grade
    excitation the grade coefficient is tied to the inertial one (module doc)."""
    x = features(speed_mps, accel_mps2, grade)
    i = np.asarray(current_a, dtype=float).ravel()
    if x.shape[0] != i.size or i.size < 2 * N_FEATURES + 1:
        raise ConfigError(f"load-model fit: {i.size} samples for {x.shape[0]} feature rows (allowed: "
                          f"equal lengths, >= {2 * N_FEATURES + 1} samples: a fit cycle of that many seconds)")
    ok = np.all(np.isfinite(x), axis=1) & np.isfinite(i)
    x_all, i_all = x[ok], i[ok]
    i_lo, i_hi = float(i_all.min()), float(i_all.max())
    band = limit_margin * (i_hi - i_lo)
    inside = (i_all > i_lo + band) & (i_all < i_hi - band)
    x, i = x_all[inside], i_all[inside]
    tied = not np.any(np.abs(x[:, 3]) > 1e-3 * G_MPS2 * np.maximum(x[:, 0], 1e-9))
    if tied:                                   # no grade: one force term of the vehicle's mass
        x = x.copy()
        x[:, 2] += x[:, 3]
        x[:, 3] = 0.0
    base = LoadModel(ocv_v=ocv_v, r_ohm=r_ohm)
    p = base.power_from_current(i)
    a1 = np.column_stack([x, np.ones(i.size)])
    beta = np.linalg.lstsq(a1, p, rcond=None)[0]
    theta_pos, theta_neg, aux = beta[:N_FEATURES], beta[:N_FEATURES], float(beta[-1])
    split = x @ theta_pos > 0
    for _ in range(max(int(passes), 1)):
        a2 = np.column_stack([x * split[:, None], x * ~split[:, None], np.ones(i.size)])
        beta = np.linalg.lstsq(a2, p, rcond=None)[0]
        theta_pos, theta_neg, aux = beta[:N_FEATURES], beta[N_FEATURES:2 * N_FEATURES], float(beta[-1])
        new = x @ theta_pos > 0
        if np.array_equal(new, split):
            break
        split = new
    if tied:
        theta_pos, theta_neg = theta_pos.copy(), theta_neg.copy()
        theta_pos[3], theta_neg[3] = theta_pos[2], theta_neg[2]
    prov = dict(provenance or {}, samples=int(i_all.size), samples_fitted=int(i.size),
                grade_tied_to_inertia=bool(tied))
    model = LoadModel(tuple(float(v) for v in theta_pos), tuple(float(v) for v in theta_neg), aux, ocv_v, r_ohm,
                      i_lo, i_hi, provenance=prov)
    p_all = np.where(x_all @ theta_pos > 0, x_all @ theta_pos, x_all @ theta_neg) + aux
    err = model.current_from_power(p_all) - i_all
    return LoadFit(model, _rms(err), _rms(i_all), int(i_all.size), int(np.count_nonzero(split)))


def interval_rms(time_s, current_a, edges) -> np.ndarray:
    """RMS of a zero-order-hold current profile over each interval [edges[k], edges[k+1])
    (the preview's per-sample value), for comparing a model's current with a plant's."""
    t, y = np.asarray(time_s, dtype=float), np.asarray(current_a, dtype=float)
    c = np.concatenate([[0.0], np.cumsum(np.diff(t) * y[:-1] ** 2)])
    e = np.clip(np.asarray(edges, dtype=float), t[0], t[-1])
    k = np.clip(np.searchsorted(t, e, side="right") - 1, 0, t.size - 2)
    cum = c[k] + (e - t[k]) * y[k] ** 2
    return np.sqrt(np.maximum(np.diff(cum) / np.maximum(np.diff(e), 1e-12), 0.0))
