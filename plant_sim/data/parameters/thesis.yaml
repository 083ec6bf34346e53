# Plant parameter set 'thesis' - written by `btms calibrate`; do not edit by hand.
name: thesis
description: 'Calibration to the thesis''s identified model (eq. 3.21), not new data:
  see btms_hil/calibrate.py for why each parameter moved.'
provenance:
  command: btms calibrate --seed 1
  git_commit: 26a800d
  date_utc: '2026-12-15T21:41:33Z'
  procedure: UDDS+FTP-75+US06 currents, fan excitation log-uniform 2-120 m/s, A1-A3
    fitted with m = 0.6
  targets:
    a1: 4.65001845538083e-06
    a2: 0.000204191388712604
    a3: -0.00475823397492004
    m: 0.6
  identified:
    a1: 4.636895267373119e-06
    a2: 0.00020419553784040636
    a3: -0.00475823397492004
  stderr:
    a1: 9.891027572448015e-09
    a2: 5.902674216479668e-07
  fixed:
    m: 'by request (thesis: m = 0.6)'
    a3: not determinable from the data (ended at its bound); held at -0.004758
  cooling_rate_vs_eq321_pct:
    '5': -1.6970961593263945
    '10': 1.9630027169750264
    '24': 5.523630067512553
    '50': 7.770026429925081
    '80': 8.923571056920032
    '120': 9.76928409799438
  iterations: 4
  public_values:
    cell_mass_kg: 0.8
    velocity_factor: 1.0
    nusselt_factor: 1.0
    resistance_factor: 1.0
module_thermal:
  cell_mass_kg: 0.387859
  natural_path_when_fan_on: false
  nusselt_factor: 0.76
  velocity_factor: 1.575825
cell:
  resistance_factor: 3.056148
