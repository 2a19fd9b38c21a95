"""Pure numerical plant simulation: arm models, integrators, sensor and actuator models.

No I/O, clocks or threads here (numpy/scipy at most), so the same objects run in-process,
in lockstep over a bus, or in real time.
"""

from .integrators import INTEGRATORS, euler_step, make_stepper, rk4_step
from .models import MODELS, ArmModel, ThreeDof, TwoLinkPlanar, get_model
from .plant import Plant
from .sensors import Encoder, TorqueActuator

__all__ = [
    "INTEGRATORS",
    "MODELS",
    "ArmModel",
    "Encoder",
    "Plant",
    "ThreeDof",
    "TorqueActuator",
    "TwoLinkPlanar",
    "euler_step",
    "get_model",
    "make_stepper",
    "rk4_step",
]
