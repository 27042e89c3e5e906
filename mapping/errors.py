"""The mapping package's own errors (rooted at :class:`flockmap.registration.errors.FlockmapError`)."""

from flockmap.errors import FlockmapError


class PoseGraphError(FlockmapError):
    """A pose-graph input was unusable (unknown or duplicate node, bad pose, non-SPD information)
    or the graph could not be solved (a node not tied to the prior)."""


class MappingError(FlockmapError):
    """A mapping setting or input is unusable (a back end's parameters, a map to export)."""
