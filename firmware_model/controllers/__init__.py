"""The thesis's sampled controllers, each implementing `firmware_model.base.SampledController`.

Every class is built as `Cls(model, phi_hat, trajectory, Cls.params_type(...))`: the arm model is
injected (evaluated at the nominal estimate phi_hat), the design constants come in as numbers.
"""

from .ch2 import Ch2AdaptiveParams, Ch2AdaptiveRobust, Ch2Params, Ch2Robust
from .ch5 import Ch5DigitalRobust, Ch5Params
from .ch6 import Ch6Hierarchical, Ch6NonHierarchical, Ch6NonHierarchicalParams, Ch6Params

SCHEMES: dict[str, type] = {
    cls.scheme: cls
    for cls in (Ch5DigitalRobust, Ch6Hierarchical, Ch6NonHierarchical, Ch2Robust, Ch2AdaptiveRobust)
}

__all__ = [
    "SCHEMES",
    "Ch2AdaptiveParams",
    "Ch2AdaptiveRobust",
    "Ch2Params",
    "Ch2Robust",
    "Ch5DigitalRobust",
    "Ch5Params",
    "Ch6Hierarchical",
    "Ch6NonHierarchical",
    "Ch6NonHierarchicalParams",
    "Ch6Params",
]
