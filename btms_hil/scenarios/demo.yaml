# The README's demo (make demo): the first 300 s of UDDS on the thesis-calibrated plant, warm pack
# (32 degC), an upsized 50 m/s fan.  The NMPC (fast solver, N_p 120 s, perfect preview) on the ECU
# sees the hill at 165-280 s coming and ramps the fan before it; the demo runs the thermostat beside
# it in MIL.  2.5x real time: about 2 minutes in the VM.
name: demo
platform: phev
cycle: udds
duration_s: 300
plant: {model: high_fidelity, parameters: thesis, cabin_temp_c: 25.0, initial_temp_c: 32.0, initial_soc: 0.85,
        step_s: 0.1}
controller: {type: nmpc, solver: fast, horizon: 120, lam: 10.0, gam: 1.0, v_max_mps: 50.0}
rig: {interface: socketcan, channel: vcan0, realtime_factor: 2.5}
control_model: control_model_thesis   # packaged (ecu_ctrl/data), identified against the thesis set
