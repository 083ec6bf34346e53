# udds_warm_nmpc with the C/GMRES solver at N_p = 30 s, a window the 1 km horizon mostly covers.
name: udds_warm_cgmres30
platform: phev
cycle: udds
plant: {model: high_fidelity, parameters: thesis, cabin_temp_c: 25.0, initial_temp_c: 33.0, initial_soc: 0.85}
controller: {type: nmpc, solver: cgmres, horizon: 30, lam: 10.0, gam: 1.0, v_max_mps: 24.0}
rig: {interface: socketcan, channel: vcan0, realtime_factor: 1.0}
control_model: control_model_thesis
