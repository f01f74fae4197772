"""lumitexel: image-based reconstruction of spatially varying BRDFs (Lensch et al. 2003)."""

from __future__ import annotations

from .brdf import Lafortune
from .capture import Capture, load_capture
from .clustering import Clustering, cluster
from .errors import InputError
from .fitting import fit_brdf
from .lumitexels import LumitexelSet, tangent_frame, to_local
from .normals import fit_normals
from .projection import SVBRDF, project
from .resample import resample

__version__ = "0.1.0"

__all__ = [
    "SVBRDF",
    "Capture",
    "Clustering",
    "InputError",
    "Lafortune",
    "LumitexelSet",
    "__version__",
    "cluster",
    "fit_brdf",
    "fit_normals",
    "load_capture",
    "project",
    "resample",
    "tangent_frame",
    "to_local",
]
