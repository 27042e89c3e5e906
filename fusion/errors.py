from flockmap.errors import FlockmapError


class FusionError(FlockmapError):
    """The filter was used out of order or received an unusable measurement."""
