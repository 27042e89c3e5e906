"""The registration package's own errors (rooted at :class:`flockmap.errors.FlockmapError`)."""

from flockmap.errors import FlockmapError


class RegistrationError(FlockmapError):
    """Registration could not produce a trustworthy transform, or its input was unusable."""
