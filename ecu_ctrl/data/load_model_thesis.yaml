# ECU load model (ecu_ctrl/load_model.py): cell current from speed, acceleration and grade.
# features: v, v3, a_v, g_grade_v; theta in W per cell; generated, do not edit by hand.
load_model:
  theta_pos:
  - 2.491607751914175
  - 0.00712049466033908
  - 32.32867513363472
  - 32.32867513363472
  theta_neg:
  - 1.8594365543998987
  - 0.004646429836122025
  - 23.013280428116996
  - 23.013280428116996
  p_aux_w: 0.6886939144576104
  ocv_v: 3.7
  r_ohm: 0.0025
  i_min_a: -120.14561877913577
  i_max_a: 199.5736170522031
provenance:
  command: btms identify-load --parameters thesis --fit udds,hwfet --validate us06
  parameters: thesis
  fit_cycles:
  - udds
  - hwfet
  fit_rms_error_a: 0.866
  fit_rms_current_a: 45.922
  samples: 2136
  samples_fitted: 2131
  grade_tied_to_inertia: true
  validation:
  - cycle: us06
    rms_error_a: 3.12
    rms_current_a: 105.051
    rms_model_a: 104.527
