# The README's demo: the first 120 s of UDDS in real time (1x, as the thesis's bench; inside the VM python is ~20x slower), NMPC (fast solver, N_p 200 s) on the ECU, warm pack.
name: demo
platform: phev
cycle: udds
duration_s: 120
plant: {model: high_fidelity, cabin_temp_c: 25.0, initial_temp_c: 33.0, initial_soc: 0.85, step_s: 0.1}
controller: {type: nmpc, solver: fast, horizon: 200, lam: 10.0, gam: 1.0, v_max_mps: 24.0}
rig: {interface: socketcan, channel: vcan0, realtime_factor: 1.0}
control_model: control_model     # packaged (ecu_ctrl/data), identified against the plant (btms identify)
