"""Errors raised by the application layer (datasets, config, CLI input)."""

from registration.errors import FlockmapError


class ConfigError(FlockmapError):
    """A config file is unreadable, has unknown keys or breaks a cross-field rule."""


class DatasetError(FlockmapError):
    """A dataset folder or one of its files is missing, malformed or inconsistent."""


class TrajectoryFileError(FlockmapError):
    """A trajectory file (TUM, KITTI, Redwood log) is missing or malformed."""


class EvaluationError(FlockmapError):
    """Two trajectories cannot be compared (too few associated poses, bad delta, degenerate alignment)."""


class RenderError(FlockmapError):
    """A snapshot could not be rendered (empty map, bad view, no off-screen backend)."""
