"""Pure numerical plant simulation: arm models, integrators, sensor and actuator models.

No I/O, clocks or threads here (numpy/scipy at most), so the same objects run in-process,
in lockstep over a bus, or in real time.
"""
