"""Light calibration: directions from a chrome sphere, intensities from a matte sphere.

Compute on arrays (:mod:`.sphere`, :mod:`.chrome`, :mod:`.matte`,
:mod:`.calibrate`); files and drawing in :mod:`.files`.
"""

from .calibrate import Calibration, FocalFit, calibrate, centred_camera, fit_focal_length
from .chrome import ChromeCalibration, Highlight, HighlightOptions, chrome_directions, find_highlight, mirror_directions
from .matte import MatteFit, fit_matte, refine_direction
from .sphere import (
    Sphere, check_camera, find_sphere, fit_circle, fit_circle_robust, pixel_rays, sphere_from_mask,
    sphere_normals, view_directions,
)

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "Calibration", "calibrate", "FocalFit", "centred_camera", "fit_focal_length",
    "ChromeCalibration", "Highlight", "HighlightOptions", "chrome_directions", "find_highlight",
    "mirror_directions",
    "MatteFit", "fit_matte", "refine_direction",
    "Sphere", "check_camera", "find_sphere", "fit_circle", "fit_circle_robust", "pixel_rays",
    "sphere_from_mask", "sphere_normals", "view_directions",
]
