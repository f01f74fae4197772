"""lumitexel: image-based reconstruction of spatially varying BRDFs (Lensch et al. 2003)."""

from __future__ import annotations

from .brdf import Lafortune
from .errors import InputError
from .lumitexels import LumitexelSet, tangent_frame, to_local

__version__ = "0.1.0"

__all__ = ["InputError", "Lafortune", "LumitexelSet", "tangent_frame", "to_local", "__version__"]
