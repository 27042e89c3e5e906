"""The root of every expected, user-facing flockmap error, and the errors of the top package.

Every error a user can cause (bad files, bad config, a failed registration) derives from
:class:`FlockmapError`; the CLI prints it as one line and exits 1. Anything else is a bug: the CLI
says "internal error" and ``-v`` shows its traceback. Each library package adds its own
subclasses (``flockmap.registration.errors``, ``flockmap.fusion.errors``, ``flockmap.mapping.errors``).
This module imports nothing, so every package can stand on it.
"""


class FlockmapError(Exception):
    """Root of every expected, user-facing error."""


class ConfigError(FlockmapError):
    """A config file is unreadable, has unknown keys or breaks a cross-field rule."""


class DatasetError(FlockmapError):
    """A dataset folder or one of its files is missing, malformed or inconsistent."""


class CloudFileError(FlockmapError):
    """A point-cloud file is missing, unreadable, empty or holds non-finite values."""


class TrajectoryFileError(FlockmapError):
    """A trajectory file (TUM, KITTI, Redwood log) is missing or malformed."""


class EvaluationError(FlockmapError):
    """Two trajectories cannot be compared (too few associated poses, bad delta, degenerate alignment)."""


class OutputError(FlockmapError):
    """An output folder cannot or must not be written (a file, unwritable, inside the input, foreign files)."""


class RenderError(FlockmapError):
    """A snapshot could not be rendered (empty map, bad view, no off-screen backend)."""
