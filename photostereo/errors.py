"""The one exception type for problems a user can cause and fix."""

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["PhotostereoError", "PhotostereoWarning"]


class PhotostereoError(ValueError):
    """Bad input, named.

    The message is one line that names the file or the parameter and says what is
    wrong with it. The command-line interface prints it as ``photostereo: error: ...``
    and exits with status 2, without a traceback.
    """


class PhotostereoWarning(UserWarning):
    """Input that photostereo repaired (e.g. light vectors normalised); the CLI prints one line."""
