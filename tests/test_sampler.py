"""EpochSampler: an order fixed by (seed, epoch), one disjoint share per DDP rank, and a skip for resuming."""

from __future__ import annotations

import pytest

from ragno.data.sampler import EpochSampler


def indices(sampler: EpochSampler) -> list[int]:
    return [i for _, i in sampler]


def test_order_depends_on_seed_and_epoch_only() -> None:
    data = range(10)
    a, b = EpochSampler(data, seed=3), EpochSampler(data, seed=3)
    assert indices(a) == indices(b) and sorted(indices(a)) == list(range(10))
    first = indices(a)
    a.set_epoch(1)
    assert indices(a) != first and sorted(indices(a)) == list(range(10))
    assert indices(EpochSampler(data, seed=4)) != first
    assert [e for e, _ in a] == [1] * 10  # each index comes with its epoch
    assert indices(EpochSampler(data, shuffle=False)) == list(range(10))


@pytest.mark.parametrize("n, ranks", [(10, 2), (11, 2), (7, 3)])
def test_ranks_share_the_epoch_without_overlap_padded_to_equal_lengths(n: int, ranks: int) -> None:
    shares = [EpochSampler(range(n), seed=1, num_replicas=ranks, rank=r) for r in range(ranks)]
    for s in shares:
        s.set_epoch(2)
    got = [indices(s) for s in shares]
    assert len({len(g) for g in got}) == 1 and all(len(s) == len(g) for s, g in zip(shares, got))
    together = [i for g in got for i in g]
    assert sorted(set(together)) == list(range(n))  # every frame, in some rank
    assert len(together) - n == (-n) % ranks  # repeated only to pad the last round
    whole = EpochSampler(range(n), seed=1)
    whole.set_epoch(2)
    interleaved = [got[r][k] for k in range(len(got[0])) for r in range(ranks)]
    assert interleaved[:n] == indices(whole)  # the shares are the one-process order dealt out


def test_skip_leaves_out_the_start_of_the_next_iteration_only() -> None:
    s = EpochSampler(range(10), seed=0)
    full = indices(s)
    s.skip_next(4)
    assert indices(s) == full[4:]
    assert indices(s) == full
    assert len(s) == 10  # the epoch's length (Lightning counts the batches from it) is unchanged
    with pytest.raises(ValueError, match="samples must be >= 0"):
        s.skip_next(-1)
