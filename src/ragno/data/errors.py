"""Errors raised at the data boundary: ``DataError`` (defined in :mod:`ragno.errors`, re-exported here
where plugins and older code import it)."""

from ragno.errors import DataError

__all__ = ["DataError"]
