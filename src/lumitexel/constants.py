"""Tolerances and numeric constants shared by the package (one place, no magic numbers)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Tolerances:
    """Numeric tolerances used across lumitexel.

    Attributes
    ----------
    unit : float
        Allowed deviation of a stored direction's length from 1 (float32 data).
    n_min, n_max : float
        Bounds of a Lafortune lobe exponent N (§6.2 keeps parameters physical).
    cz_min : float
        Smallest allowed lobe coefficient Cz (Cz > 0 keeps the lobe alive).
    exp_max : float
        Largest exponent fed to ``exp`` inside kernels (overflow guard).
    peak_factor : float
        A fitted lobe's peak value ``max(|Cx|, Cz)^N`` may exceed the largest BRDF value
        seen in the fitted samples (``max r / u_z``) by at most this factor; beyond it the
        lobe is scaled down (a lobe shaped only by far-from-peak samples otherwise
        extrapolates to overflow in unobserved directions).
    """

    unit: float = 1e-3
    n_min: float = 1.0
    n_max: float = 1e4
    cz_min: float = 1e-6
    exp_max: float = 300.0
    peak_factor: float = 10.0


tol = Tolerances()
