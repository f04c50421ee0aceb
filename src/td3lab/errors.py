"""The error types that the CLI turns into one line on stderr."""


class UsageError(Exception):
    """Bad input from the user: the CLI prints its message as one line and exits with 2."""


class RunFailed(Exception):
    """A run that could not go on (a full disk, another OS error while writing): the CLI
    prints its message as one line and exits with 1. Its last checkpoint is intact."""


class StateError(ValueError):
    """A state dict that does not fit the part loading it; the message says which value.
    Whoever read the file turns it into a UsageError that names the file."""
