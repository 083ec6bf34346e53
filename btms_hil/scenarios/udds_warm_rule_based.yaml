# UDDS from a warm pack (33 degC, e.g. after a previous trip) with the Prius's rule-based fan
# (on at 35 degC, off at 33 degC).  The pair to udds_warm_nmpc (thesis Figure 5.10).
name: udds_warm_rule_based
platform: phev
cycle: udds
plant: {model: high_fidelity, parameters: thesis, cabin_temp_c: 25.0, initial_temp_c: 33.0, initial_soc: 0.85}
controller: {type: rule_based, v_max_mps: 24.0, lam: 10.0, gam: 1.0}
rig: {interface: socketcan, channel: vcan0, realtime_factor: 10.0}
control_model: control_model_thesis   # packaged (ecu_ctrl/data), identified against the thesis set (btms identify --parameters thesis)
