"""PyTorch side of the data: a Dataset over windows, ``collate`` and ``make_loader``."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from fsfnet.errors import InputError


class Windows(Protocol):
    """Anything indexable that holds sample dicts, e.g. :class:`OccWindows` or a list."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> dict[str, Any]: ...


class WindowDataset(Dataset[dict[str, Any]]):
    """A torch ``Dataset`` over any sequence of sample dicts (e.g. :class:`OccWindows`)."""

    def __init__(self, windows: Windows) -> None:
        self.windows = windows

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.windows[index]


def collate(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack sample dicts into a batch: arrays -> tensors (dtypes kept), str/int -> lists.

    ``history`` (H, X, Y, Z) uint8 becomes ``(B, H, X, Y, Z)`` uint8, masks stay bool,
    poses float64, trajectories float32; ``scene`` becomes a list of names and ``start`` an
    int64 tensor.
    """
    if not samples:
        raise InputError("collate needs at least one sample")
    batch: dict[str, Any] = {}
    for key, first in samples[0].items():
        values = [sample[key] for sample in samples]
        if isinstance(first, np.ndarray):
            batch[key] = torch.from_numpy(np.stack(values))
        elif isinstance(first, bool | str):
            batch[key] = list(values)
        elif isinstance(first, int | np.integer):
            batch[key] = torch.tensor(values, dtype=torch.int64)
        elif isinstance(first, torch.Tensor):
            batch[key] = torch.stack(values)
        else:
            batch[key] = list(values)
    return batch


def default_workers() -> int:
    """Loader workers for this machine: 2, or fewer where fewer cores are available."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return min(2, cores or 1)


def make_loader(
    dataset: Windows | Dataset[dict[str, Any]],
    batch_size: int = 1,
    shuffle: bool = False,
    workers: int | None = None,
    *,
    device: torch.device | str | None = None,
    drop_last: bool = False,
    seed: int | None = None,
    prefetch: int = 4,
    sampler: Sampler[int] | None = None,
) -> DataLoader[dict[str, Any]]:
    """A DataLoader that keeps a training loop fed on a few cores.

    ``workers`` processes (default :func:`default_workers`) read and decompress the frames,
    stay alive between epochs and keep ``prefetch`` batches each in flight; memory is pinned
    only when ``device`` is CUDA. ``seed`` makes the shuffle order reproducible; a
    ``sampler`` (e.g. the distributed one) decides the order instead of ``shuffle``.
    """
    if batch_size < 1:
        raise InputError(f"batch_size must be >= 1, got {batch_size}")
    workers = default_workers() if workers is None else int(workers)
    if workers < 0:
        raise InputError(f"workers must be >= 0, got {workers}")
    if sampler is not None and shuffle:
        raise InputError("give either shuffle=True or a sampler, not both")
    if not isinstance(dataset, Dataset):
        dataset = WindowDataset(dataset)
    pin = device is not None and torch.device(device).type == "cuda"
    generator = torch.Generator().manual_seed(seed) if seed is not None else None
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle,
        sampler=sampler,
        num_workers=workers,
        collate_fn=collate,
        pin_memory=pin,
        drop_last=drop_last,
        persistent_workers=workers > 0,
        prefetch_factor=prefetch if workers > 0 else None,
        generator=generator,
    )
