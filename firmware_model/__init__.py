"""Pure numerical firmware: the thesis's sampled controllers and their design procedures.

No clocks, threads or I/O. A controller is a discrete-time system with declared period(s) and
explicit state (see `firmware_model.base`). The arm model is injected: any object with the
interface of `plant_sim.models.ArmModel` (mass_matrix, bias, regressor, E, n, m, blocks), evaluated
here at the firmware's nominal estimate phi_hat; this package never imports plant_sim.
"""
