# The README's demo: the first 300 s of UDDS at 10x real time (50 ms plant step: the VM runs python ~20x slower), NMPC with the fast solver on the ECU.
name: demo
platform: phev
cycle: udds
duration_s: 300
plant: {model: high_fidelity, cabin_temp_c: 25.0, initial_temp_c: 30.0, initial_soc: 0.85, step_s: 0.05}
controller: {type: nmpc, solver: fast, horizon: 50, lam: 10.0, gam: 0.001, v_max_mps: 24.0}
rig: {interface: socketcan, channel: vcan0, realtime_factor: 10.0}
control_model: control_model.yaml   # identified against the plant (btms identify)
