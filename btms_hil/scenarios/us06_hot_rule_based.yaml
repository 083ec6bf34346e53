# The fault suite's base (btms_hil/testcases): a hot 120 s window of US06 (aggressive driving),
# cabin air at 35 C and the module starting at 36 C, so the thermostat fan (on at 35 C, off at
# 33 C, 24 m/s) cycles and the plant's safe fan (24 m/s) is visible in the temperature.
name: us06_hot_rule_based
platform: phev
cycle: us06
duration_s: 120
plant: {model: high_fidelity, cabin_temp_c: 35.0, initial_temp_c: 36.0, initial_soc: 0.85}
controller: {type: rule_based, v_max_mps: 24.0, lam: 10.0, gam: 0.0}
rig: {interface: socketcan, channel: vcan0, realtime_factor: 1.0}
control_model: control_model
