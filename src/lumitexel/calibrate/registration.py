"""Camera pose from a silhouette image and the mesh (paper §4; Lensch et al. 2001).

The energy is a chamfer distance: the mesh's silhouette rim for a pose (edges between
a front- and a back-facing triangle, sampled at their end points and midpoints) is
projected into the image, and each rim point contributes its distance to the nearest
edge pixel of the captured silhouette (a distance transform of the silhouette's
outline, bilinearly interpolated, so the energy is smooth in the pose).  Rim points
hidden inside the silhouette (interior folds) are handled by a robust (soft-L1) loss.
The pose (rotation vector and translation relative to the initial pose) is found by
``scipy.optimize.least_squares``, coarse to fine over an image pyramid (factors 4, 2,
1).  The final silhouette mismatch is reported as the XOR area of the rendered and the
captured silhouettes relative to the captured area.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["RegistrationResult", "register_silhouette", "silhouette_mask"]


@dataclass
class RegistrationResult:
    world_to_camera: np.ndarray
    mismatch: float  #: XOR area / captured silhouette area
    converged: bool


def silhouette_mask(raycaster, camera, world_to_camera) -> np.ndarray:
    """(H, W) bool: pixels whose camera ray hits the mesh."""
    from ..geometry import camera_rays

    h, w = camera.height, camera.width
    ys, xs = np.mgrid[0:h, 0:w]
    pix = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    org, d = camera_rays(camera, np.asarray(world_to_camera, np.float64), pix)
    _, face, _ = raycaster.intersect(org, d)
    return (face >= 0).reshape(h, w)


def _pose(x, base):
    import cv2

    r, _ = cv2.Rodrigues(x[:3].reshape(3, 1))
    m = np.eye(4)
    m[:3, :3] = r @ base[:3, :3]
    m[:3, 3] = r @ base[:3, 3] + x[3:]
    return m


def _sdt(mask, band: float = 8.0):
    """Signed distance to the silhouette outline (inside positive), clipped to a band."""
    from scipy.ndimage import distance_transform_edt

    if not mask.any():
        return np.full(mask.shape, -band)
    d = distance_transform_edt(mask) - distance_transform_edt(~mask)
    return np.clip(d, -band, band)


def _scaled_camera(camera, f):
    from dataclasses import replace

    return replace(camera, width=max(int(round(camera.width * f)), 8),
                   height=max(int(round(camera.height * f)), 8), fx=camera.fx * f,
                   fy=camera.fy * f, cx=(camera.cx + 0.5) * f - 0.5,
                   cy=(camera.cy + 0.5) * f - 0.5)  # fmt: skip


def register_silhouette(mesh, camera, silhouette, initial_world_to_camera, *,
                        levels=(4, 2, 1), where: str = "view") -> RegistrationResult:  # fmt: skip
    """Refine a camera pose so the mesh's silhouette matches ``silhouette`` (H, W) bool.

    Raises
    ------
    InputError
        If the silhouette is empty or the optimization leaves a mismatch above 10 %
        (registration did not converge; the message names ``where``).
    """
    import cv2
    from scipy.optimize import minimize

    from ..geometry import Raycaster

    sil = np.asarray(silhouette) > 0
    if sil.sum() < 50:
        raise InputError(f"{where}: the silhouette image is (nearly) empty")
    rc = Raycaster(mesh)
    base = np.asarray(initial_world_to_camera, dtype=np.float64)
    depth = float(np.linalg.norm(base[:3, :3] @ rc.centre + base[:3, 3]))
    x = np.zeros(6)
    converged = True
    for lv in levels:
        f = 1.0 / lv
        cam = _scaled_camera(camera, f)
        small = cv2.resize(sil.astype(np.uint8), (cam.width, cam.height),
                           interpolation=cv2.INTER_AREA) > 0  # fmt: skip
        target = _sdt(small)

        def energy(p, cam=cam, target=target):
            rend = silhouette_mask(rc, cam, _pose(p, base))
            return float(np.mean((_sdt(rend) - target) ** 2))

        # initial steps: about two pixels of this level in every parameter
        px = 2.0 / (cam.fx)
        step = np.array([px, px, px * 0.5, px * depth, px * depth, px * depth * 5])
        res = minimize(energy, x, method="Powell",
                       options={"xtol": 0.05, "ftol": 1e-5, "maxfev": 1500,
                                "direc": np.diag(step)})  # fmt: skip
        x = res.x
        converged = converged and bool(res.success)
    m = _pose(x, base)
    rend = silhouette_mask(rc, camera, m)
    mismatch = float((rend ^ sil).sum() / sil.sum())
    if mismatch > 0.1:
        raise InputError(
            f"{where}: silhouette registration did not converge (mismatch {mismatch:.1%} of the "
            "silhouette area); check the initial pose (within ~10° and 10 % of the object size)"
        )
    return RegistrationResult(m, mismatch, converged)
