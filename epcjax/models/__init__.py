"""The three plant models as diffrax-ready vector fields: `M0` (16 states), `M1`, `M2` (3 states)."""

from .base import HybridPlant, PlantModel, Sparsity, ValveChamberPlant
from .m0 import M0
from .m1 import M1
from .m2 import M2
from .metered import METER_NAMES, Metered

MODELS = {"m0": M0, "m1": M1, "m2": M2}


def make_model(name: str, params=None, smoothing=None) -> PlantModel:
    """``make_model("m0")`` etc., with MODEL.md's defaults unless given."""
    from ..params import default_params
    from ..smoothing import DEFAULT, parse_smoothing

    key = name.lower()
    if key not in MODELS:
        raise ValueError(f"model must be one of {sorted(MODELS)}, got {name!r}")
    params = default_params(key) if params is None else params
    smoothing = DEFAULT if smoothing is None else parse_smoothing(smoothing)
    return MODELS[key](params=params, smoothing=smoothing)


__all__ = ["PlantModel", "HybridPlant", "Sparsity", "ValveChamberPlant", "M0", "M1", "M2", "Metered", "METER_NAMES", "MODELS", "make_model"]
