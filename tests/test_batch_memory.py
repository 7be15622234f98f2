"""Batches made in DataLoader workers: in shared segments, recycled only once released."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
import torch
from test_network import TINY, _random_points
from torch.utils.data import DataLoader, Dataset
from wysiwyg.model import batch_memory
from wysiwyg.model.batch_memory import release, stacked
from wysiwyg.model.pillars import pillarize


class Batches(Dataset):
    """Pillars of random points of varying counts (so segments of other sizes get reused: their
    features, mask and coords), a stacked tensor, and how many segments this process has made so
    far."""

    def __len__(self) -> int:
        return len(self.points)

    def __init__(self, n: int, recycle: bool = True) -> None:
        rng = np.random.default_rng(5)
        self.points = [_random_points(rng, int(rng.integers(50, 600)), 2, 2.0) for _ in range(n)]
        self.recycle = recycle

    def __getitem__(self, i: int):
        with batch_memory.recycling() if self.recycle else contextlib.nullcontext():
            p = pillarize(self.points[i], TINY.grid, max_points=6, max_pillars=60)
            parts = [torch.arange(6, dtype=torch.float32).reshape(2, 3) * (i + k) for k in range(i % 3 + 1)]
            stack = stacked(parts)
        pool = batch_memory._worker_pool()
        return p.features, p.mask, p.coords, stack, pool.made if pool else 0


TENSORS = 4  # pooled tensors a batch


def _reference(ds: Batches) -> list:
    return [ds[i][:TENSORS] for i in range(len(ds))]


@pytest.mark.parametrize("strategy", ["file_descriptor", "file_system"])
def test_released_batches_are_recycled_and_every_batch_equals_the_one_made_here(strategy: str) -> None:
    """Handed over by file descriptor (torch's default) or by name (training's, share_by_name)."""
    before = torch.multiprocessing.get_sharing_strategy()
    torch.multiprocessing.set_sharing_strategy(strategy)
    try:
        ds = Batches(24)
        want = _reference(ds)
        made = []
        for i, (*tensors, n_made) in enumerate(DataLoader(ds, batch_size=None, num_workers=1)):
            assert all(t.is_shared() and batch_memory.is_pooled(t) for t in tensors)
            assert all(torch.equal(t, w) for t, w in zip(tensors, want[i], strict=True))
            made.append(n_made)
            release(tensors)
    finally:
        torch.multiprocessing.set_sharing_strategy(before)
    # four segments a batch; the worker runs ahead by its prefetch (2), so a handful of batches'
    # segments are in flight at once, and the rest are recycled
    assert made[-1] <= TENSORS * 6 < TENSORS * len(ds)
    # the consumer keeps its last released segments mapped, a bounded number of them, until told
    # that their workers are gone
    assert 0 < len(batch_memory._kept) <= batch_memory._KEPT
    batch_memory.forget_released()
    assert not batch_memory._kept


def test_batches_never_released_are_never_overwritten() -> None:
    ds = Batches(12)
    want = _reference(ds)
    kept = list(DataLoader(ds, batch_size=None, num_workers=1))  # all held, none released
    assert kept[-1][TENSORS] == TENSORS * len(ds)  # a new segment for every tensor
    for got, ref in zip(kept, want, strict=True):
        assert all(torch.equal(g, r) for g, r in zip(got[:TENSORS], ref, strict=True))


def test_batches_made_without_recycling_are_not_kept_by_the_worker() -> None:
    ds = Batches(8, recycle=False)
    want = _reference(ds)
    for i, (*tensors, made) in enumerate(DataLoader(ds, batch_size=None, num_workers=1)):
        assert tensors[0].is_shared() and made == 0  # shared, but not from the pool
        assert all(torch.equal(t, w) for t, w in zip(tensors, want[i], strict=True))
        release(tensors)  # harmless


def test_release_leaves_tensors_made_outside_a_worker_alone() -> None:
    t = torch.zeros(10)
    shared = torch.zeros(10).share_memory_()
    release([t, shared, stacked([torch.ones(3)])])
    assert not batch_memory.is_pooled(shared) and t.sum() == 0 and shared.sum() == 0


def test_stacked_equals_torch_stack() -> None:
    parts = [torch.arange(6.0).reshape(2, 3) * k for k in range(3)]
    assert torch.equal(stacked(parts), torch.stack(parts)) and torch.equal(stacked(parts[:1]), parts[0][None])
