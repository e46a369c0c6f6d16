"""Errors raised at the data boundary."""


class DataError(ValueError):
    """Bad input data: the message names the file or option and what is wrong."""
