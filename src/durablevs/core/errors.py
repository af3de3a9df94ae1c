"""One exception type for every user-facing problem; the CLI prints its message as one line."""


class DVSError(Exception):
    """Bad input or an impossible request. The message says what, what was expected and what was found."""
