# Control-oriented model (eq. 3.19) identified against the high-fidelity plant, parameter set 'public':
# 'btms identify --parameters public' (24 runs of the UDDS + FTP-75 + US06 currents, stratified fan
# excitation 2-120 m/s, A1 and A2 fitted with m = 0.6; A3 held at eq. 3.21's value because the
# data do not determine it).  Standard errors and validation (HWFET, not in the fit): the
# identification.json that command writes.
a1: 6.26039466041705e-07
a2: 0.00010161836657306815
a3: -0.00475823397492004
m: 0.6
n_cells: 3
a4: .nan
a5: .nan
