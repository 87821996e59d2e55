"""The one exception type users see for bad input."""


class OPPOError(ValueError):
    """Bad input to oppo-sb: the message is one line that names the problem and the fix."""
