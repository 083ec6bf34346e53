"""Controllers from a scenario's ``controller:`` mapping (the ECU owns these keys).

    controller: {type: nmpc, solver: ipopt, shooting: single, horizon: 10, lam: 10, gam: 0.001,
                 v_max_mps: 24, preview: perfect}

Types and their keys (every type also accepts ``sample_s``):

  rule_based     on_temp_c (35), off_temp_c (33), v_max_mps (24: the fan's "on" velocity),
                 inlet_margin_k (unset: the thesis thermostat; K: fan only while the inlet is that much cooler)
  always_on      velocity_mps (default v_max_mps, 24)
  pid            setpoint_c (temp_ref_c), v_max_mps, tau_c_s (100), op_temp_c (35),
                 op_velocity_mps (v_max/2), op_inlet_temp_c (25), anti_windup, kp + ti_s
                 (explicit gains instead of the SIMC rule)
  nmpc           every NmpcConfig field; solver ipopt | sqp -> ecu_ctrl.nmpc.Nmpc,
                 fast | rti | cgmres -> ecu_ctrl.fast_nmpc.FastNmpc (imported lazily; extra
                 keys backend, gmres_kmax, dummy_weight, zeta)
  dp             NmpcConfig fields (weights, bounds, sample_s) + dp_levels (48), dp_nodes (401),
                 dp_mode (policy | schedule); needs the perfect trip profile
  ev_nmpc        every EvNmpcConfig field
  ev_pid         setpoint_c (25), p_max_w (5000), tau_c_s (600), op_soc (0.8), anti_windup, kp + ti_s
  ev_dp          EvNmpcConfig fields + dp_levels (41), dp_nodes (401)
  ev_rule_based  on_temp_c (24), off_temp_c (25), power_w (1000)

The scoring keys (NmpcConfig's cost fields for the PHEV types, EvNmpcConfig's for the EV
types: lam, gam, temp_ref_c, ...) are accepted by every type of the platform, so a sweep
can score a rule-based run with the NMPC's weights (btms_hil.mil.cost_config).

``preview`` (nmpc, ev_nmpc): perfect (default; the trip CSV) | persistence | smoothed,
as a string or a mapping {mode: smoothed, tau_s: 120}.

Bad input raises ``ControllerSpecError`` (a ValueError) naming the key and what is
allowed; nothing is silently defaulted or ignored.
"""
from __future__ import annotations

import math
from dataclasses import fields
from pathlib import Path

from .control_model import ControlModelParams
from .controller import Controller
from .ev_model import EvModelParams
from .nmpc_config import NmpcConfig


class ControllerSpecError(ValueError):
    """A controller mapping with an unknown key or a value out of range."""


PHEV_TYPES = ("rule_based", "always_on", "pid", "nmpc", "dp")
EV_TYPES = ("ev_nmpc", "ev_pid", "ev_dp", "ev_rule_based")
TYPES = PHEV_TYPES + EV_TYPES
FAST_SOLVERS = ("fast", "rti", "cgmres")
PREVIEW_MODES = ("perfect", "persistence", "smoothed")

_NMPC_FIELDS = {f.name for f in fields(NmpcConfig)}
_SCORE_FIELDS = {"lam", "gam", "cost", "adaptive_a", "adaptive_b", "temp_ref_c", "temp_min_c",
                 "temp_max_c", "soft_bound_weight"}


def _ev_fields() -> set[str]:
    from .ev_controllers import EvNmpcConfig

    return {f.name for f in fields(EvNmpcConfig)}


_EV_SCORE_FIELDS = {"lam", "gam", "temp_ref_c", "temp_min_c", "temp_max_c", "soc_min", "soc_max",
                    "soft_bound_weight", "soc_bound_weight"}

# type-specific keys -> kind ("num", "int", "str", "any")
_OWN_KEYS = {
    "rule_based": {"on_temp_c": "num", "off_temp_c": "num", "v_max_mps": "num", "sample_s": "num",
                   "inlet_margin_k": "num"},
    "always_on": {"velocity_mps": "num", "v_max_mps": "num", "sample_s": "num"},
    "pid": {"setpoint_c": "num", "v_max_mps": "num", "sample_s": "num", "tau_c_s": "num",
            "op_temp_c": "num", "op_velocity_mps": "num", "op_inlet_temp_c": "num",
            "anti_windup": "str", "kp": "num", "ti_s": "num"},
    "nmpc": {"preview": "any", "backend": "str", "gmres_kmax": "int", "dummy_weight": "num", "zeta": "num"},
    "dp": {"dp_levels": "int", "dp_nodes": "int", "dp_mode": "str"},
    "ev_nmpc": {"preview": "any"},
    "ev_pid": {"setpoint_c": "num", "p_max_w": "num", "sample_s": "num", "tau_c_s": "num", "op_soc": "num",
               "anti_windup": "str", "kp": "num", "ti_s": "num"},
    "ev_dp": {"dp_levels": "int", "dp_nodes": "int"},
    "ev_rule_based": {"on_temp_c": "num", "off_temp_c": "num", "power_w": "num", "sample_s": "num"},
}


def _allowed_keys(ctype: str) -> dict[str, str]:
    keys = {"type": "str", **_OWN_KEYS[ctype]}
    nmpc_kinds = {f.name: ("str" if f.type in ("str", str) else "int" if f.type in ("int", int) else "num")
                  for f in fields(NmpcConfig)}
    if ctype in ("nmpc", "dp"):
        keys.update({k: nmpc_kinds[k] for k in _NMPC_FIELDS})
    elif ctype in PHEV_TYPES:
        keys.update({k: nmpc_kinds[k] for k in _SCORE_FIELDS})
    else:
        from .ev_controllers import EvNmpcConfig

        ev_kinds = {f.name: ("str" if f.type in ("str", str) else "int" if f.type in ("int", int) else "num")
                    for f in fields(EvNmpcConfig)}
        if ctype in ("ev_nmpc", "ev_dp"):
            keys.update(ev_kinds)
        else:
            keys.update({k: ev_kinds[k] for k in _EV_SCORE_FIELDS})
    if ctype == "dp":
        keys.pop("solver", None)
        keys.pop("shooting", None)
    return keys


def _check_kind(key: str, value, kind: str) -> None:
    if kind == "any":
        return
    if kind == "str":
        if not isinstance(value, str):
            raise ControllerSpecError(f"controller.{key} = {value!r} must be a string")
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ControllerSpecError(f"controller.{key} = {value!r} must be a number")
    if kind == "int" and int(value) != value:
        raise ControllerSpecError(f"controller.{key} = {value!r} must be an integer")
    if not math.isfinite(value) and key not in ("ti_s",):
        raise ControllerSpecError(f"controller.{key} = {value!r} must be finite")


def parse_controller_spec(spec: dict) -> dict:
    """Validate a controller mapping; returns a normalised copy (ints for integer keys).
    Value ranges are checked by building the settings objects (NmpcConfig.validate etc.)."""
    if not isinstance(spec, dict):
        raise ControllerSpecError(f"controller must be a mapping, got {type(spec).__name__}")
    ctype = spec.get("type")
    if ctype not in TYPES:
        raise ControllerSpecError(f"controller.type = {ctype!r} is out of range (allowed: {' | '.join(TYPES)})")
    allowed = _allowed_keys(ctype)
    unknown = sorted(set(spec) - set(allowed))
    if unknown:
        raise ControllerSpecError(f"controller ({ctype}): unknown key(s) {unknown} "
                                  f"(allowed: {', '.join(sorted(allowed))})")
    out = {}
    for k, v in spec.items():
        _check_kind(k, v, allowed[k])
        out[k] = int(v) if allowed[k] == "int" else float(v) if allowed[k] == "num" else v
    if ctype == "nmpc" or ctype == "ev_nmpc":
        _preview_spec(out.get("preview", "perfect"))
    if ctype == "nmpc" and out.get("solver", "ipopt") not in FAST_SOLVERS:
        for k in ("backend", "gmres_kmax", "dummy_weight", "zeta"):
            if k in out:
                raise ControllerSpecError(f"controller.{k} applies to solver fast | rti | cgmres only "
                                          f"(solver is {out.get('solver', 'ipopt')!r})")
    if ("kp" in out) != ("ti_s" in out):
        raise ControllerSpecError("controller: give both kp and ti_s (explicit PI gains) or neither (SIMC rule)")
    # ranges: build the settings objects that validate themselves
    try:
        if ctype in ("nmpc", "dp"):
            _nmpc_config(out).validate()
        elif ctype in ("ev_nmpc", "ev_dp"):
            _ev_config(out).validate()
    except ValueError as exc:
        raise ControllerSpecError(str(exc)) from None
    return out


def _preview_spec(p) -> dict:
    if isinstance(p, str):
        p = {"mode": p}
    if not isinstance(p, dict) or p.get("mode", "perfect") not in PREVIEW_MODES:
        raise ControllerSpecError(f"controller.preview = {p!r} is out of range (allowed: "
                                  f"{' | '.join(PREVIEW_MODES)}, or a mapping {{mode: ..., tau_s: ...}})")
    allowed = {"mode", "tau_s", "initial_current_a", "initial_traction_power_w"}
    bad = sorted(set(p) - allowed)
    if bad:
        raise ControllerSpecError(f"controller.preview: unknown key(s) {bad} (allowed: {sorted(allowed)})")
    return dict(p)


def _nmpc_config(spec: dict) -> NmpcConfig:
    return NmpcConfig(**{k: v for k, v in spec.items() if k in _NMPC_FIELDS})


def _ev_config(spec: dict):
    from .ev_controllers import EvNmpcConfig

    ev = _ev_fields()
    return EvNmpcConfig(**{k: v for k, v in spec.items() if k in ev})


def _provider(spec: dict, source):
    """The preview provider: a given provider object, or one built from the spec's mode
    (perfect needs the trip CSV)."""
    from .preview import PerfectPreview, PersistencePreview, SmoothedPreview

    if source is not None and hasattr(source, "window"):
        return source
    p = _preview_spec(spec.get("preview", "perfect"))
    mode = p.pop("mode", "perfect")
    if mode == "perfect":
        if p:
            raise ControllerSpecError(f"controller.preview (perfect): unknown key(s) {sorted(p)}")
        if source is None:
            raise ControllerSpecError("controller: preview 'perfect' needs the trip prediction CSV "
                                      "(time_s,current_a[,traction_power_w]); none was given")
        return PerfectPreview.from_csv(Path(source))
    if mode == "persistence":
        if "tau_s" in p:
            raise ControllerSpecError("controller.preview.tau_s applies to mode smoothed only")
        return PersistencePreview(**p)
    return SmoothedPreview(**p)


def _trip_provider(source):
    """Whole-trip profile for DP (a PerfectPreview or the trip CSV)."""
    from .preview import PerfectPreview

    if source is not None and hasattr(source, "window"):
        return source
    if source is None:
        raise ControllerSpecError("controller: dp needs the trip prediction CSV (the whole trip's load)")
    return PerfectPreview.from_csv(Path(source))


def make_controller(spec: dict, params: ControlModelParams | EvModelParams | None = None,
                    preview_provider=None) -> Controller:
    """Build the controller of a scenario.

    ``params``: the PHEV control-model parameters (ControlModelParams; default the thesis's)
    or, for the EV types, EvModelParams (a ControlModelParams given to an EV type is
    ignored: the EV model has its own parameters).  ``preview_provider``: a provider
    object (``window``/``observe``) or the path of the trip prediction CSV.

    The returned controller carries ``preview_provider`` (None when it needs no preview)
    and ``preview_samples`` (how many samples of preview each step wants).
    """
    s = parse_controller_spec(spec)
    ctype = s["type"]
    phev_params = params if isinstance(params, ControlModelParams) else ControlModelParams()
    ev_params = params if isinstance(params, EvModelParams) else EvModelParams()
    try:
        ctrl = _build(ctype, s, phev_params, ev_params, preview_provider)
    except ControllerSpecError:
        raise
    except ValueError as exc:
        raise ControllerSpecError(f"controller ({ctype}): {exc}") from None
    ctrl.preview_provider = _provider(s, preview_provider) if ctype in ("nmpc", "ev_nmpc") else None
    if not hasattr(ctrl, "preview_samples"):
        ctrl.preview_samples = 0
    ctrl.spec = s
    return ctrl


def _build(ctype: str, s: dict, phev: ControlModelParams, ev: EvModelParams, source) -> Controller:
    from . import ev_controllers as evc
    from .dp import DpController, default_velocity_set
    from .pid import PidController
    from .rule_based import AlwaysOnController, RuleBasedController

    sample_s = float(s.get("sample_s", 1.0))
    v_max = float(s.get("v_max_mps", 24.0))
    if ctype == "rule_based":
        return RuleBasedController(s.get("on_temp_c", 35.0), s.get("off_temp_c", 33.0), v_max, sample_s,
                                   s.get("inlet_margin_k"))
    if ctype == "always_on":
        if "velocity_mps" in s and "v_max_mps" in s and s["velocity_mps"] != s["v_max_mps"]:
            raise ControllerSpecError("controller (always_on): give velocity_mps or v_max_mps, "
                                      "not two different values")
        return AlwaysOnController(float(s.get("velocity_mps", v_max)), sample_s)
    if ctype == "pid":
        setpoint = float(s.get("setpoint_c", s.get("temp_ref_c", 25.0)))
        aw = s.get("anti_windup", "back_calculation")
        if "kp" in s:
            return PidController(s["kp"], s["ti_s"], 0.0, setpoint, v_max, sample_s, aw)
        return PidController.from_model(phev, setpoint, v_max, sample_s, s.get("op_temp_c", 35.0),
                                        s.get("op_velocity_mps"), s.get("op_inlet_temp_c", 25.0),
                                        s.get("tau_c_s", 100.0), aw)
    if ctype == "nmpc":
        cfg = _nmpc_config(s)
        if cfg.solver in FAST_SOLVERS:
            from .fast_nmpc import FastNmpc     # the other backend; imported only when asked for

            extra = {k: s[k] for k in ("backend", "gmres_kmax", "dummy_weight", "zeta") if k in s}
            return FastNmpc(cfg, phev, **extra)
        from .nmpc import Nmpc

        return Nmpc(cfg, phev)
    if ctype == "dp":
        cfg = _nmpc_config(s)
        mode = s.get("dp_mode", "policy")
        levels = s.get("dp_levels", 48)
        return DpController(cfg, phev, _trip_provider(source), velocity_set_mps=default_velocity_set(cfg, levels),
                            n_nodes=s.get("dp_nodes", 401), mode=mode)
    if ctype == "ev_nmpc":
        return evc.EvNmpc(_ev_config(s), ev)
    if ctype == "ev_pid":
        sample_ev = float(s.get("sample_s", 40.0))
        setpoint = float(s.get("setpoint_c", s.get("temp_ref_c", 25.0)))
        aw = s.get("anti_windup", "back_calculation")
        p_max = float(s.get("p_max_w", 5000.0))
        if "kp" in s:
            return evc.EvPidController(s["kp"], s["ti_s"], setpoint, p_max, sample_ev, aw)
        return evc.EvPidController.from_model(ev, setpoint, p_max, sample_ev, s.get("tau_c_s", 600.0),
                                              s.get("op_soc", 0.8), aw)
    if ctype == "ev_dp":
        cfg = _ev_config(s)
        levels = s.get("dp_levels", 41)
        if levels < 2:
            raise ControllerSpecError(f"controller.dp_levels = {levels} is out of range (allowed: >= 2)")
        return evc.EvDpController(cfg, ev, _trip_provider(source),
                                  power_set_w=evc.ev_default_power_set(cfg, levels), n_nodes=s.get("dp_nodes", 401))
    if ctype == "ev_rule_based":
        return evc.EvRuleBasedController(s.get("on_temp_c", 24.0), s.get("off_temp_c", 25.0),
                                         s.get("power_w", 1000.0), float(s.get("sample_s", 40.0)))
    raise ControllerSpecError(f"controller.type = {ctype!r} is out of range (allowed: {' | '.join(TYPES)})")
