# Hot cabin (issue 12 item 6): cabin air 38 degC, pack at 34 degC, UDDS, the thesis's thermostat.
# It switches on at 35 degC and blows hotter air over the pack; compare controller.inlet_margin_k: 1.0
# (fan only while the inlet is >= 1 K cooler than the module) and the fan off.
name: udds_hot_cabin_rule_based
platform: phev
cycle: udds
plant: {model: high_fidelity, parameters: thesis, cabin_temp_c: 38.0, initial_temp_c: 34.0, initial_soc: 0.85}
controller: {type: rule_based, v_max_mps: 24.0}
rig: {interface: socketcan, channel: vcan0, realtime_factor: 10.0}
control_model: control_model_thesis   # packaged (ecu_ctrl/data), identified against the thesis set (btms identify --parameters thesis)
