"""``threads=auto``: the main process leaves one core per DataLoader worker."""

from __future__ import annotations

import os

import pytest
import torch

from ragno.errors import ConfigError
from ragno.runtime.threads import apply_cpu_threads, cpu_threads


def test_auto_leaves_a_core_per_worker() -> None:
    cores = os.cpu_count() or 1
    assert cpu_threads("auto", 0) == cores
    assert cpu_threads("auto", 1) == max(1, cores - 1)
    assert cpu_threads("auto", cores + 5) == 1
    assert cpu_threads(3, 2) == 3 and cpu_threads(None, 2) is None


@pytest.mark.parametrize("bad", [0, -1, "many", 1.5, True])
def test_bad_values_name_the_option(bad) -> None:
    with pytest.raises(ConfigError, match="threads must be auto, null or a positive integer"):
        cpu_threads(bad, 0)


def test_apply_sets_torch_threads() -> None:
    saved = torch.get_num_threads()
    try:
        assert apply_cpu_threads(1, 0) == 1 == torch.get_num_threads()
        assert apply_cpu_threads(None, 0) == 1  # null leaves it as it is
    finally:
        torch.set_num_threads(saved)
