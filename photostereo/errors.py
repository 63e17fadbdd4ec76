"""The one exception type for problems a user can cause and fix."""

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["PhotostereoError", "PhotostereoWarning"]


class PhotostereoError(ValueError):
    """Bad input, named.

    The message is one line that names the file or the parameter and says what is
    wrong with it. The command-line interface prints it as ``photostereo: error: ...``
    and exits with status 2, without a traceback.

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the argument).

    Examples
    --------
    >>> from photostereo import synthetic
    >>> from photostereo.errors import PhotostereoError
    >>> try:
    ...     synthetic.render(synthetic.sphere((8, 8)), synthetic.grid_lights(2, 2), bit_depth=12)
    ... except PhotostereoError as error:
    ...     print(error)
    bit_depth: must be 8 or 16, got 12
    """


class PhotostereoWarning(UserWarning):
    """Input that photostereo repaired (e.g. light vectors normalised); the CLI prints one line.

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the argument).

    Examples
    --------
    >>> import warnings
    >>> import numpy as np
    >>> from photostereo.conventions import check_light_directions
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     lights = check_light_directions("lights.txt", [[0.0, 0.0, 2.0], [0.6, 0.0, 0.8], [0.0, 0.6, 0.8]],
    ...                                     normalise=True)
    >>> caught[0].category.__name__, np.round(lights[0], 3).tolist()
    ('PhotostereoWarning', [0.0, 0.0, 1.0])
    """
