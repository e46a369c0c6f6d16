"""CPU threads of the main process when DataLoader workers share the cores.

PyTorch's intra-op pool uses every core by default, and each DataLoader worker is one more busy
process: on a small CPU (this project's 2 cores with 2 workers) the pool's threads and the workers
oversubscribe the cores, and OpenMP threads waiting for each other then cost far more than the extra
thread gains. ``threads=auto`` leaves one core per worker.
"""

from __future__ import annotations

import os
from typing import Any

import torch

from ragno.errors import ConfigError


def cpu_threads(option: Any, workers: int, name: str = "threads") -> int | None:
    """The intra-op thread count ``option`` asks for: ``auto`` (the cores left by ``workers``, at
    least 1), ``null`` (PyTorch's default: None) or a positive int.

    Raises:
        ConfigError: anything else, naming ``name``.
    """
    if option is None:
        return None
    if isinstance(option, str) and option == "auto":
        return max(1, (os.cpu_count() or 1) - max(0, int(workers)))
    if isinstance(option, bool) or not isinstance(option, int) or option < 1:
        raise ConfigError(f"{name} must be auto, null or a positive integer, got {option!r}")
    return int(option)


def apply_cpu_threads(option: Any, workers: int, name: str = "threads") -> int:
    """Set ``torch.set_num_threads`` from ``option`` (see ``cpu_threads``); returns the count in use."""
    n = cpu_threads(option, workers, name)
    if n is not None:
        torch.set_num_threads(n)
    return torch.get_num_threads()
