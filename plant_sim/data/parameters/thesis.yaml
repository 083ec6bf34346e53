# Plant parameter set 'thesis' - written by `btms calibrate`; do not edit by hand.
name: thesis
description: 'Calibration to the thesis''s identified model (eq. 3.21), not new data:
  see btms_hil/calibrate.py for why each parameter moved.'
provenance:
  command: btms calibrate --seed 1
  git_commit: aeeec64
  date_utc: '2026-12-15T22:08:55Z'
  procedure: 24 runs of the UDDS+FTP-75+US06 currents, stratified fan excitation 2-120
    m/s, A1 and A2 fitted (A3 held at eq. 3.21's value, m = 0.6)
  targets:
    a1: 4.65001845538083e-06
    a2: 0.000204191388712604
    a3: -0.00475823397492004
    m: 0.6
  identified:
    a1: 4.669471499492343e-06
    a2: 0.00018896546807849822
    a3: -0.00475823397492004
  stderr:
    a1: 1.7301700727709692e-07
    a2: 8.931660235368947e-06
  fixed:
    a3: by request
    m: 'by request (thesis: m = 0.6)'
  cooling_rate_vs_eq321_pct:
    '5': -0.2973191457248947
    '10': 3.55167091797135
    '24': 7.302463791384262
    '50': 9.672013052030781
    '80': 10.88973820813106
    '120': 11.782906522178415
  iterations: 4
  public_values:
    cell_mass_kg: 0.8
    velocity_factor: 1.0
    nusselt_factor: 1.0
    resistance_factor: 1.0
module_thermal:
  cell_mass_kg: 0.359635
  natural_path_when_fan_on: false
  nusselt_factor: 0.76
  velocity_factor: 1.436103
cell:
  resistance_factor: 3.056148
