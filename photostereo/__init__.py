"""photostereo: photometric stereo for rough diffuse surfaces."""

__version__ = "0.1.0"

from photostereo.errors import PhotostereoError
from photostereo.stack import ImageStack

__all__ = ["PhotostereoError", "ImageStack", "__version__"]
