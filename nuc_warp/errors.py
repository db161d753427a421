"""Exceptions of nuc-warp."""


class InputError(ValueError):
    """Bad user input: a missing or malformed file, a bad option, or outputs
    that would be overwritten. The CLI prints its message on one line and exits
    with status 2."""
