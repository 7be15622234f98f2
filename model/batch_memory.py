"""Where a batch's large tensors are made: in shared memory inside a DataLoader worker.

A worker hands each batch to the training process through shared memory; a tensor made in
ordinary memory is copied there when the batch is sent (a fresh shared segment, every page
faulted in, then the copy: 35 ms for the 55 MB of a paper-config batch on the 2-core machine).
Made there in the first place, it is sent as a handle.
"""

from __future__ import annotations

import math

import torch
from torch.utils.data import get_worker_info


def batch_zeros(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """A zeroed tensor for a batch: in shared memory in a DataLoader worker, else ordinary."""
    if get_worker_info() is None:
        return torch.zeros(shape, dtype=dtype)
    nbytes = math.prod(shape) * torch.empty((), dtype=dtype).element_size()
    storage = torch.UntypedStorage._new_shared(max(nbytes, 1))  # fresh shared pages read as zeros
    return torch.empty(0, dtype=dtype).set_(storage, 0, shape)


def stacked(tensors: list[torch.Tensor]) -> torch.Tensor:
    """torch.stack into a :func:`batch_zeros` tensor; outside a worker, one tensor is not copied
    (a view with a batch axis)."""
    if len(tensors) == 1 and get_worker_info() is None:
        return tensors[0].unsqueeze(0)
    out = batch_zeros((len(tensors), *tensors[0].shape), tensors[0].dtype)
    return torch.stack(tensors, out=out)
