"""Exceptions raised for invalid input. Numerical failures are statuses on result objects, never exceptions."""


class HydraInputError(ValueError):
    """Invalid user input: the message names what was wrong and what is allowed."""
