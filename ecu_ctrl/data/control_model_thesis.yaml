# Control-oriented model (eq. 3.19) identified against the high-fidelity plant, parameter set 'thesis':
# 'btms identify --parameters thesis' (24 runs of the UDDS + FTP-75 + US06 currents, stratified fan
# excitation 2-120 m/s, A1 and A2 fitted with m = 0.6; A3 held at eq. 3.21's value because the
# data do not determine it).  Standard errors and validation (HWFET, not in the fit): the
# identification.json that command writes.
a1: 4.669471935447257e-06
a2: 0.0001889655018436434
a3: -0.00475823397492004
m: 0.6
n_cells: 3
a4: .nan
a5: .nan
