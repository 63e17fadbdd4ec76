"""photostereo: photometric stereo for rough diffuse surfaces.

The curated public API; everything else lives in its module (see the README's
layout). Every module but the errors loads on first use, so ``import photostereo`` stays
quick (and the command's start, before it can turn Ctrl-C into one line, short).

``photostereo.integrate`` is both the module and, called, the function
:func:`photostereo.integrate.integrate`, whatever has been imported.
"""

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

# Public, here and throughout: a name in this __all__, or in the __all__ of its module
# (modules whose names start with an underscore are private; their __all__ only says what
# the package uses). Every public function and class has References and Examples sections,
# whose examples the test suite runs (tests/test_docstrings.py, pytest --doctest-modules).
__all__ = ["PhotostereoError", "__version__", *_PUBLIC]


def __getattr__(name):
    if name == "integrate":
        # The module of that name is callable as the function (photostereo.integrate),
        # so importing the submodule, which sets this attribute, changes nothing.
        return import_module(_PUBLIC[name])
    if name in _PUBLIC:
        value = getattr(import_module(_PUBLIC[name]), name)
        globals()[name] = value  # bound once: later look-ups do not come here
        return value
    raise AttributeError(f"module 'photostereo' has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
