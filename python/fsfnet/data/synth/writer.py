"""Writes synthetic scenes in exactly the Occ3D-nuScenes layout the reader reads."""

from __future__ import annotations

import pickle
import shutil
import zipfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from fsfnet.data.occ3d import info_file_name
from fsfnet.data.synth.scene import SceneData, SynthConfig, make_scene
from fsfnet.errors import InputError
from fsfnet.geometry import matrix_to_quaternion, trajectory_in_frame

FUTURE_STEPS = 6  # gt_ego_fut_trajs length, as in OccWorld's pickles
TURN_METRES = 2.0  # lateral offset after 3 s that makes pose_mode a turn


def frame_infos(scene: str, data: SceneData, rng: np.random.Generator) -> list[dict[str, Any]]:
    """The info-pickle entries of a scene's frames (OccWorld keys)."""
    poses = data.poses
    infos = []
    for t in range(len(poses)):
        future = poses[t : t + FUTURE_STEPS + 1]
        local = trajectory_in_frame(future, 0)  # (n, 2), row 0 is (0, 0)
        steps = np.zeros((FUTURE_STEPS, 2), np.float32)
        valid = np.zeros(FUTURE_STEPS, np.float32)
        steps[: len(local) - 1] = np.diff(local, axis=0)
        valid[: len(local) - 1] = 1.0
        lateral = float(local[-1, 1])
        # one-hot driving command: turn right, turn left, go straight
        mode = (
            [1, 0, 0]
            if lateral <= -TURN_METRES
            else [0, 1, 0]
            if lateral >= TURN_METRES
            else [0, 0, 1]
        )
        infos.append(
            {
                "token": "".join(f"{v:02x}" for v in rng.integers(0, 256, 16)),
                "scene_name": scene,
                "frame_idx": t,
                "timestamp": 1_500_000_000_000_000 + 500_000 * t,
                "ego2global_translation": poses[t, :3, 3].tolist(),
                "ego2global_rotation": matrix_to_quaternion(poses[t, :3, :3]).tolist(),
                "gt_ego_fut_trajs": steps,
                "gt_ego_fut_masks": valid,
                "pose_mode": mode,
            }
        )
    return infos


def save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Like ``np.savez_compressed`` (same format), with fast zlib level 1 compression."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
        for key, array in arrays.items():
            with archive.open(f"{key}.npy", "w") as handle:
                np.lib.format.write_array(handle, np.ascontiguousarray(array), allow_pickle=False)


def write_scene(gts: Path, scene: str, data: SceneData, infos: list[dict[str, Any]]) -> None:
    """One ``labels.npz`` per frame: semantics, mask_lidar, mask_camera, all uint8."""
    for t, info in enumerate(infos):
        folder = gts / scene / info["token"]
        folder.mkdir(parents=True, exist_ok=True)
        arrays = {
            "semantics": data.semantics[t],
            "mask_lidar": data.mask_lidar[t].astype(np.uint8),
            "mask_camera": data.mask_camera[t].astype(np.uint8),
        }
        save_npz(folder / "labels.npz", arrays)


def split_sizes(
    scenes: int, split_val: int | None = None, split_test: int = 0
) -> tuple[int, int, int]:
    """(train, val, test) scene counts of :func:`generate`; ``split_val`` None: a fifth of
    the scenes left after the test ones, >= 1."""
    if not 0 <= split_test <= scenes:
        raise InputError(f"split_test must be in [0, scenes={scenes}], got {split_test}")
    rest = scenes - split_test
    if split_val is None:
        split_val = max(1, rest // 5) if rest >= 2 else 0
    if not 0 <= split_val <= rest:
        raise InputError(f"split_val must be in [0, scenes - split_test = {rest}], got {split_val}")
    return rest - split_val, split_val, split_test


def generate(
    out: str | Path,
    scenes: int = 4,
    frames: int = 40,
    seed: int = 0,
    *,
    grid: tuple[int, int, int] = (200, 200, 16),
    split_val: int | None = None,
    split_test: int = 0,
    progress: bool = True,
    overwrite: bool = False,
    **knobs: Any,
) -> Path:
    """Write ``scenes`` synthetic scenes of ``frames`` frames into ``out`` (Occ3D layout).

    The last ``split_test`` scenes form a ``test`` split (written only when > 0: Occ3D has
    none; it keeps a final evaluation apart from the scenes that pick checkpoints), the
    ``split_val`` before them (default a fifth, at least one when there are two or more) the
    ``val`` split, the rest ``train``. ``knobs`` are :class:`SynthConfig` fields
    (``border_noise``, ``flicker``, ``occlusion``, ``holes``, ``density``, ``hills``, ``roughness``,
    ``pose_jitter_deg``). Scene ``i`` depends only on ``(seed, i)``. Returns ``out``.

    A folder that already holds a dataset is refused, so two datasets never mix; with
    ``overwrite`` an earlier synthetic one is deleted whole first (a dataset fsfnet synth did
    not write is never touched).
    """
    if scenes < 1 or frames < 1:
        raise InputError(f"scenes and frames must be >= 1, got {scenes}, {frames}")
    train_count, val_count, _ = split_sizes(scenes, split_val, split_test)
    unknown = set(knobs) - set(SynthConfig.__dataclass_fields__)
    if unknown:
        raise InputError(f"unknown synth knob(s) {sorted(unknown)}")
    size_x, size_y, size_z = (int(g) for g in grid)
    config = replace(SynthConfig(), grid=(size_x, size_y, size_z), **knobs)
    config.validate()
    out = Path(out)
    _refuse_foreign_pickles(out)
    gts = out / "gts"
    _clear_earlier_dataset(out, overwrite)
    gts.mkdir(parents=True, exist_ok=True)
    splits: dict[str, dict[str, list]] = {"train": {}, "val": {}}
    if split_test:
        splits["test"] = {}
    names = ["train"] * train_count + ["val"] * val_count + ["test"] * split_test
    for i in tqdm(range(scenes), desc="synth scenes", unit="scene", disable=not progress or None):
        rng = np.random.default_rng([seed, i])
        name = f"scene-{i:04d}"
        data = make_scene(rng, frames, config)
        infos = frame_infos(name, data, rng)
        write_scene(gts, name, data, infos)
        splits[names[i]][name] = infos
    for split, infos_by_scene in splits.items():
        meta = {
            "version": "fsfnet-synth-1",
            "seed": seed,
            "grid": list(config.grid),
            "config": vars(config),
        }
        with open(out / info_file_name(split), "wb") as handle:
            pickle.dump({"infos": infos_by_scene, "metadata": meta}, handle)
    for split in {"train", "val", "test"} - splits.keys():
        # an earlier run's split: its scenes may now belong to another split
        (out / info_file_name(split)).unlink(missing_ok=True)
    return out


def _clear_earlier_dataset(out: Path, overwrite: bool) -> None:
    """Refuse a folder holding a dataset, or (``overwrite``) delete the synthetic one in it."""
    pickles = [out / info_file_name(s) for s in ("train", "val", "test")]
    pickles = [p for p in pickles if p.is_file()]
    gts = out / "gts"
    labels = gts.is_dir() and any(gts.iterdir())
    if not (pickles or labels):
        return
    if not overwrite:
        raise InputError(
            f"{out} already holds a dataset: overwrite replaces it whole "
            "(fsfnet synth --overwrite), or write the new one elsewhere"
        )
    if labels and not pickles:
        raise InputError(
            f"{gts} holds labels without fsfnet synth's info pickles: not replacing them, "
            "write the synthetic dataset elsewhere"
        )
    for path in pickles:
        path.unlink()
    if gts.is_dir():
        shutil.rmtree(gts)


def _refuse_foreign_pickles(out: Path) -> None:
    """Fail before writing anything if ``out`` holds info pickles that fsfnet synth did not
    write (a real dataset's, say), since generating overwrites or deletes them."""
    for split in ("train", "val", "test"):
        path = out / info_file_name(split)
        if not path.is_file():
            continue
        try:
            with open(path, "rb") as handle:
                version = str(pickle.load(handle)["metadata"]["version"])
        except Exception:  # anything unreadable or foreign is not ours to replace
            version = ""
        if not version.startswith("fsfnet-synth"):
            raise InputError(
                f"{path} is not from fsfnet synth: write the synthetic dataset elsewhere"
            )
