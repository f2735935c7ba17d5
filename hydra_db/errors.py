"""Exceptions raised for invalid input. Numerical failures are statuses on result objects, never exceptions."""


class HydraInputError(ValueError):
    """Invalid user input: the message names what was wrong and what is allowed (CLI exit status 2)."""


class HydraRuntimeError(RuntimeError):
    """Valid input, but the work cannot be done against what is there, e.g. a database that holds no run yet
    (CLI exit status 1)."""
