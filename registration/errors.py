"""The one root error type of flockmap, and the registration package's own.

Every error a user can cause (bad files, bad config, failed registration) derives from
:class:`FlockmapError`. The CLI turns it into one line on stderr and exit code 1; anything
else is a bug and keeps its traceback. ``registration`` is the lowest package of the stack, so
the root lives here and ``fusion``, ``mapping`` and ``app`` derive their own from it.
"""


class FlockmapError(Exception):
    """Root of every expected, user-facing error."""


class RegistrationError(FlockmapError):
    """Registration could not produce a trustworthy transform, or its input was unusable."""


class CloudFileError(FlockmapError):
    """A point-cloud file is missing, unreadable, empty or holds non-finite values."""
