"""The error types that the CLI turns into one line on stderr."""


class UsageError(Exception):
    """Bad input from the user: the CLI prints its message as one line and exits with 2."""


class RunFailed(Exception):
    """A run that could not go on (a full disk, another OS error while writing): the CLI
    prints its message as one line and exits with 1. Its last checkpoint is intact."""


class StateError(ValueError):
    """A state dict that does not fit the part loading it; the message says which value.
    Whoever read the file turns it into a UsageError that names the file."""


class Diverged(Exception):
    """A run whose losses, actions or weights became NaN or infinite: nothing non-finite
    was written, run.json says `diverged`, and the CLI prints the message as one line and
    exits with 3. `step` is where it was seen."""

    def __init__(self, message: str, step: int) -> None:
        super().__init__(message)
        self.step = step
