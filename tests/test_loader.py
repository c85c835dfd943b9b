"""collate and make_loader: batches equal to stacking the samples by hand."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fsfnet.data.loader import WindowDataset, collate, make_loader
from fsfnet.data.occ3d import OccWindows
from fsfnet.errors import InputError
from test_occ3d import GRID, write_dataset


@pytest.fixture(scope="module")
def windows(tmp_path_factory: pytest.TempPathFactory) -> OccWindows:
    root = tmp_path_factory.mktemp("occ")
    write_dataset(root, {"scene-a": 12, "scene-b": 10})
    return OccWindows(root, "train", grid=GRID)


def test_collate_stacks_and_keeps_dtypes(windows: OccWindows) -> None:
    samples = [windows[0], windows[3], windows[6]]
    batch = collate(samples)
    for key in ("history", "future", "mask_camera", "mask_lidar", "ego_poses", "future_traj"):
        assert isinstance(batch[key], torch.Tensor)
        np.testing.assert_array_equal(batch[key].numpy(), np.stack([s[key] for s in samples]))
    assert batch["history"].dtype == torch.uint8 and batch["history"].shape == (3, 4, *GRID)
    assert batch["mask_camera"].dtype == torch.bool
    assert batch["ego_poses"].dtype == torch.float64 and batch["future_traj"].dtype == torch.float32
    assert batch["scene"] == ["scene-a", "scene-a", "scene-b"]
    assert batch["start"].tolist() == [0, 3, 1]
    with pytest.raises(InputError):
        collate([])


@pytest.mark.parametrize("workers", [0, 2])
def test_loader_batches_match_the_samples(windows: OccWindows, workers: int) -> None:
    loader = make_loader(windows, batch_size=4, shuffle=False, workers=workers)
    assert loader.persistent_workers == (workers > 0) and not loader.pin_memory
    starts = []
    for index, batch in enumerate(loader):
        expected = collate([windows[i] for i in range(4 * index, min(4 * index + 4, len(windows)))])
        torch.testing.assert_close(batch["history"], expected["history"])
        torch.testing.assert_close(batch["rel_motion"], expected["rel_motion"])
        starts += batch["start"].tolist()
    assert len(starts) == len(windows)


def test_shuffle_is_reproducible_with_a_seed(windows: OccWindows) -> None:
    def order(seed: int) -> list[tuple[str, int]]:
        loader = make_loader(windows, batch_size=2, shuffle=True, workers=0, seed=seed)
        return [(s, int(t)) for b in loader for s, t in zip(b["scene"], b["start"], strict=True)]

    assert order(1) == order(1)
    assert sorted(order(1)) == sorted(order(2)) and len(order(1)) == len(windows)
    assert order(1) != order(2)


def test_plain_sequences_and_bad_arguments(tmp_path: Path) -> None:
    samples = [{"x": np.full((2,), i, np.int16), "name": f"n{i}"} for i in range(5)]
    batches = list(make_loader(samples, batch_size=2, workers=0))
    assert [b["x"].tolist() for b in batches] == [[[0, 0], [1, 1]], [[2, 2], [3, 3]], [[4, 4]]]
    assert len(WindowDataset(samples)) == 5
    with pytest.raises(InputError, match="batch_size"):
        make_loader(samples, batch_size=0)
    with pytest.raises(InputError, match="workers"):
        make_loader(samples, workers=-1)
    with pytest.raises(InputError, match="sampler"):
        make_loader(samples, shuffle=True, sampler=torch.utils.data.SequentialSampler(samples))
    ordered = make_loader(samples, 2, sampler=torch.utils.data.SequentialSampler(samples))
    assert [b["x"].tolist() for b in ordered] == [b["x"].tolist() for b in batches]
