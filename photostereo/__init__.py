"""photostereo: photometric stereo for rough diffuse surfaces.

The curated public API; everything else lives in its module (see the README's
layout). Every module but the errors loads on first use, so ``import photostereo`` stays
quick (and the command's start, before it can turn Ctrl-C into one line, short).

``photostereo.integrate`` is the function :func:`photostereo.integrate.integrate`,
whatever has been imported: the submodule of the same name is reached with
``from photostereo.integrate import integrate_lsq`` or
``importlib.import_module("photostereo.integrate")``.
"""

import sys
import types
from importlib import import_module

from photostereo.errors import PhotostereoError

__version__ = "0.1.0"

_PUBLIC = {
    "ImageStack": "photostereo.stack",
    "load_stack": "photostereo.io",
    "estimate_normals": "photostereo.estimate",
    "NormalEstimate": "photostereo.estimate",
    "reconstruct": "photostereo.pipeline",
    "Reconstruction": "photostereo.pipeline",
    "save": "photostereo.output",
    "integrate": "photostereo.integrate",
    "height_to_mesh": "photostereo.mesh",
    "export_mesh": "photostereo.mesh",
    "angular_error": "photostereo.evaluate",
    "evaluate_normals": "photostereo.evaluate",
    "radiance": "photostereo.reflectance",
}

__all__ = ["PhotostereoError", "__version__", *_PUBLIC]


def __getattr__(name):
    if name in _PUBLIC:
        value = getattr(import_module(_PUBLIC[name]), name)
        globals()[name] = value  # bound once: later look-ups do not come here
        return value
    raise AttributeError(f"module 'photostereo' has no attribute {name!r}")


def __dir__():
    return sorted(__all__)


class _Package(types.ModuleType):
    """The package's module type: a submodule named like a public function cannot replace it.

    Importing a submodule sets it as an attribute of its package (the import system
    does ``setattr(photostereo, "integrate", <module photostereo.integrate>)``);
    for a name of the curated API the function or class of that name is bound
    instead, whether the submodule is a file or a package.
    """

    def __setattr__(self, name, value):
        if (name in _PUBLIC and isinstance(value, types.ModuleType)
                and value.__name__ == f"{__name__}.{name}" and hasattr(value, name)):
            value = getattr(value, name)
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
