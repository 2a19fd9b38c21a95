from .base import ArmModel, inverse, matmul, matvec, norm, solve
from .three_dof import ThreeDof
from .two_link import TwoLinkPlanar

MODELS: dict[str, type[ArmModel]] = {cls.name: cls for cls in (TwoLinkPlanar, ThreeDof)}


def get_model(name: str) -> ArmModel:
    try:
        return MODELS[name]()
    except KeyError:
        raise KeyError(f"unknown arm model {name!r} (known: {', '.join(sorted(MODELS))})") from None


__all__ = ["ArmModel", "MODELS", "ThreeDof", "TwoLinkPlanar", "get_model", "inverse", "matmul", "matvec", "norm", "solve"]
