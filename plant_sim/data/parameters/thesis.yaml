# Plant parameter set 'thesis' - written by `btms calibrate`; do not edit by hand.
name: thesis
description: 'Calibration to the thesis''s identified model (eq. 3.21), not new data:
  see btms_hil/calibrate.py for why each parameter moved.'
provenance:
  command: btms calibrate --seed 1
  git_commit: f64e297
  date_utc: '2026-12-15T22:02:48Z'
  procedure: 16 runs of the UDDS+FTP-75+US06 currents, stratified fan excitation 2-120
    m/s, A1 and A2 fitted (A3 held at eq. 3.21's value, m = 0.6)
  targets:
    a1: 4.65001845538083e-06
    a2: 0.000204191388712604
    a3: -0.00475823397492004
    m: 0.6
  identified:
    a1: 4.656528729764151e-06
    a2: 0.0001893812669964557
    a3: -0.00475823397492004
  stderr:
    a1: 2.109556956887408e-07
    a2: 1.0973054795269575e-05
  fixed:
    a3: by request
    m: 'by request (thesis: m = 0.6)'
  cooling_rate_vs_eq321_pct:
    '5': -0.8724998647564042
    '10': 2.9470518921121736
    '24': 6.6688182693902975
    '50': 9.01986198417044
    '80': 10.228027283445806
    '120': 11.114162452399846
  iterations: 7
  public_values:
    cell_mass_kg: 0.8
    velocity_factor: 1.0
    nusselt_factor: 1.0
    resistance_factor: 1.0
module_thermal:
  cell_mass_kg: 0.362888
  natural_path_when_fan_on: false
  nusselt_factor: 0.76
  velocity_factor: 1.443098
cell:
  resistance_factor: 3.056148
