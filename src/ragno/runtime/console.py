"""The Rich console that tables are printed on."""

from __future__ import annotations

from rich.console import Console


def wide_console() -> Console:
    """A console for tables: the terminal's width, or 200 columns when output is piped or captured."""
    console = Console()
    return console if console.is_terminal else Console(width=200)
