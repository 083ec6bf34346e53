# udds_warm_nmpc with the preview from the trip frames on the bus (TRIP_PREVIEW, TRIP_HORIZON) and the
# ECU's load model instead of the trip-prediction CSV; the 1 km horizon covers ~60-100 s of the
# 400 s window, the rest is flagged preview_outside (python -m btms_hil.preview_value udds_warm_nmpc).
# UDDS from a warm pack with the NMPC: Table 5.1 row (UDDS, N_p 400 s, w1 10, w2 1, V_max 24),
# solved by the structure-exploiting fast solver (same optimum as IPOPT, which takes ~0.1-0.6 s per step here: solver: ipopt).
name: udds_warm_nmpc_bus
platform: phev
cycle: udds
plant: {model: high_fidelity, parameters: thesis, cabin_temp_c: 25.0, initial_temp_c: 33.0, initial_soc: 0.85}
controller: {type: nmpc, solver: fast, horizon: 400, lam: 10.0, gam: 1.0, v_max_mps: 24.0, preview: bus}
rig: {interface: socketcan, channel: vcan0, realtime_factor: 10.0}
control_model: control_model_thesis   # packaged (ecu_ctrl/data), identified against the thesis set (btms identify --parameters thesis)
