"""Light calibration: directions from a chrome sphere, intensities from a matte sphere.

Compute on arrays (:mod:`.sphere`, :mod:`.chrome`, :mod:`.matte`,
:mod:`.calibrate`); files and drawing in :mod:`.files`.
"""

from .calibrate import Calibration, calibrate
from .chrome import ChromeCalibration, Highlight, HighlightOptions, chrome_directions, find_highlight, mirror_directions
from .matte import MatteFit, fit_matte, refine_direction
from .sphere import Sphere, find_sphere, fit_circle, fit_circle_robust, sphere_from_mask, sphere_normals

__all__ = [
    "Calibration", "calibrate",
    "ChromeCalibration", "Highlight", "HighlightOptions", "chrome_directions", "find_highlight",
    "mirror_directions",
    "MatteFit", "fit_matte", "refine_direction",
    "Sphere", "find_sphere", "fit_circle", "fit_circle_robust", "sphere_from_mask", "sphere_normals",
]
