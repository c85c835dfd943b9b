"""The Occ3D-nuScenes reader on hand-written datasets with known poses, and its error paths."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from fsfnet.data.occ3d import OccWindows, info_file_name, load_labels
from fsfnet.errors import DataError, InputError

GRID = (8, 6, 4)


def write_dataset(
    root: Path,
    lengths: dict[str, int],
    split: str = "train",
    pickle_dir: Path | None = None,
    seed: int = 0,
) -> dict[str, list[dict]]:
    """Scenes of random frames; frame t of a scene is at x = 2 t m, heading 90 deg after t=3."""
    rng = np.random.default_rng(seed)
    infos: dict[str, list[dict]] = {}
    for scene, length in lengths.items():
        frames = []
        for t in range(length):
            token = f"{scene}-tok{t:03d}"
            folder = root / "gts" / scene / token
            folder.mkdir(parents=True)
            np.savez_compressed(
                folder / "labels.npz",
                semantics=rng.integers(0, 18, GRID).astype(np.uint8),
                mask_lidar=rng.integers(0, 2, GRID).astype(np.uint8),
                mask_camera=rng.integers(0, 2, GRID).astype(np.uint8),
            )
            yaw = np.pi / 2 if t > 3 else 0.0
            frames.append(
                {
                    "token": token,
                    "ego2global_translation": [2.0 * t, 0.0, 0.0],
                    "ego2global_rotation": [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)],
                    "gt_ego_fut_trajs": np.zeros((6, 2), np.float32),
                    "pose_mode": [0, 0, 1],
                }
            )
        infos[scene] = frames
    with open((pickle_dir or root) / info_file_name(split), "wb") as handle:
        pickle.dump({"infos": infos, "metadata": {}}, handle)
    return infos


def read(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as npz:
        return {key: npz[key] for key in npz.files}


def test_windows_are_every_start_of_every_scene(tmp_path: Path) -> None:
    write_dataset(tmp_path, {"scene-a": 12, "scene-b": 8})
    windows = OccWindows(tmp_path, "train", grid=GRID)
    assert len(windows) == (12 - 8 + 1) + (8 - 8 + 1)
    starts = [(windows[i]["scene"], windows[i]["start"]) for i in range(len(windows))]
    assert starts == [("scene-a", s) for s in range(5)] + [("scene-b", 0)]
    with pytest.warns(UserWarning, match="scene-b"):  # 8 frames < 5 + 6: skipped
        occworld = OccWindows.with_protocol(tmp_path, "train", "occworld", grid=GRID)
    assert (occworld.history, occworld.future) == (5, 6)
    assert len(occworld) == 12 - 11 + 1
    assert occworld[1]["history"].shape == (5, *GRID) and occworld[1]["future"].shape == (6, *GRID)
    assert occworld[1]["rel_motion"].shape == (10, 4, 4)


def test_sample_frames_masks_and_dtypes(tmp_path: Path) -> None:
    write_dataset(tmp_path, {"scene-a": 9})
    sample = OccWindows(tmp_path, "train", history=3, future=2, grid=GRID)[1]
    gts = tmp_path / "gts" / "scene-a"
    files = [read(gts / f"scene-a-tok{t:03d}" / "labels.npz") for t in range(1, 6)]
    np.testing.assert_array_equal(sample["history"], np.stack([f["semantics"] for f in files[:3]]))
    np.testing.assert_array_equal(sample["future"], np.stack([f["semantics"] for f in files[3:]]))
    np.testing.assert_array_equal(
        sample["mask_camera"], np.stack([f["mask_camera"] == 1 for f in files[3:]])
    )
    np.testing.assert_array_equal(
        sample["mask_lidar"], np.stack([f["mask_lidar"] == 1 for f in files[3:]])
    )
    assert sample["history"].dtype == np.uint8 and sample["mask_camera"].dtype == np.bool_
    assert sample["ego_poses"].shape == (5, 4, 4) and sample["rel_motion"].shape == (4, 4, 4)
    assert sample["history_traj"].dtype == np.float32 and sample["future_traj"].shape == (2, 2)


def test_known_poses_give_known_motion_and_trajectories(tmp_path: Path) -> None:
    write_dataset(tmp_path, {"scene-a": 9})
    # start 1: frames 1..8; the last history frame is frame 4 (at x = 8 m, heading +y)
    sample = OccWindows(tmp_path, "train", grid=GRID)[1]
    # frames 1 -> 2: 2 m straight ahead, so a static point moves 2 m backwards
    expected = np.eye(4)
    expected[0, 3] = -2.0
    np.testing.assert_allclose(sample["rel_motion"][0], expected, atol=1e-12)
    # frames 3 -> 4: the ego moves 2 m along global x and turns left by 90 degrees
    # a point p in frame 3 is at global p + (6, 0); in frame 4: R(-90) (p + (6, 0) - (8, 0))
    expected = np.array([[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 2.0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(sample["rel_motion"][2], expected, atol=1e-12)
    # history frames 1..4 at global x = 2, 4, 6, 8: in frame 4 (heading +y) they lie to the right
    np.testing.assert_allclose(sample["history_traj"], [[0, 6], [0, 4], [0, 2], [0, 0]], atol=1e-6)
    # future frames 5..8 at x = 10..16 m: ahead in global x = to the right (-y) of frame 4
    np.testing.assert_allclose(
        sample["future_traj"], [[0, -2], [0, -4], [0, -6], [0, -8]], atol=1e-5
    )


def test_pickle_named_explicitly_or_found_one_level_up(tmp_path: Path) -> None:
    root = tmp_path / "nuscenes"
    root.mkdir()
    write_dataset(root, {"scene-a": 8}, split="val", pickle_dir=tmp_path)  # OccWorld's layout
    assert len(OccWindows(root, "val", grid=GRID)) == 1
    moved = tmp_path / "elsewhere.pkl"
    (tmp_path / info_file_name("val")).rename(moved)
    assert len(OccWindows(root, "val", grid=GRID, info_file=moved)) == 1
    with pytest.raises(DataError, match=info_file_name("val")):
        OccWindows(root, "val", grid=GRID)


def test_missing_labels_file_is_named(tmp_path: Path) -> None:
    write_dataset(tmp_path, {"scene-a": 8})
    victim = tmp_path / "gts" / "scene-a" / "scene-a-tok005" / "labels.npz"
    victim.unlink()
    with pytest.raises(DataError, match="scene-a-tok005"):
        OccWindows(tmp_path, "train", grid=GRID)
    lazy = OccWindows(tmp_path, "train", grid=GRID, check_files=False)
    with pytest.raises(DataError, match="scene-a-tok005"):
        lazy[0]


@pytest.mark.parametrize(
    ("arrays", "message"),
    [
        ({"semantics": np.zeros((8, 6, 5), np.uint8)}, "shape"),
        ({"semantics": np.full(GRID, 18, np.uint8)}, "labels outside"),
        ({"semantics": np.zeros(GRID, np.float32)}, "dtype"),
        ({"mask_lidar": None}, "missing key"),
    ],
)
def test_malformed_labels_file_is_named(tmp_path: Path, arrays: dict, message: str) -> None:
    write_dataset(tmp_path, {"scene-a": 8})
    victim = tmp_path / "gts" / "scene-a" / "scene-a-tok006" / "labels.npz"
    content = read(victim)
    for key, value in arrays.items():
        if value is None:
            del content[key]
        else:
            content[key] = value
    np.savez(victim, **content)
    windows = OccWindows(tmp_path, "train", grid=GRID)
    with pytest.raises(DataError, match=message) as info:
        windows[0]
    assert "scene-a-tok006" in str(info.value)


def test_corrupt_files_are_named(tmp_path: Path) -> None:
    write_dataset(tmp_path, {"scene-a": 8})
    victim = tmp_path / "gts" / "scene-a" / "scene-a-tok002" / "labels.npz"
    victim.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(DataError, match="scene-a-tok002"):
        load_labels(victim, GRID)
    pkl = tmp_path / info_file_name("train")
    for junk in (b"garbage", b"garbage\n"):  # the second makes pickle raise ValueError
        pkl.write_bytes(junk)
        with pytest.raises(DataError, match=info_file_name("train")):
            OccWindows(tmp_path, "train", grid=GRID)
    bad_pose = {"token": "t0", "ego2global_translation": "abc", "ego2global_rotation": [1, 0, 0, 0]}
    with open(pkl, "wb") as handle:
        pickle.dump({"infos": {"scene-a": [bad_pose]}}, handle)
    with pytest.raises(DataError, match=r"(?s)train.*scene-a.*t0"):
        OccWindows(tmp_path, "train", grid=GRID)
    with open(pkl, "wb") as handle:
        pickle.dump({"infos": {"scene-a": [{"token": "x"}]}}, handle)
    with pytest.raises(DataError, match="lacks"):
        OccWindows(tmp_path, "train", grid=GRID)
    with open(pkl, "wb") as handle:
        pickle.dump([1, 2, 3], handle)
    with pytest.raises(DataError, match="infos"):
        OccWindows(tmp_path, "train", grid=GRID)


def test_frames_out_of_time_order_or_repeated_are_refused(tmp_path: Path) -> None:
    infos = write_dataset(tmp_path, {"scene-a": 6, "scene-b": 6})
    pkl = tmp_path / info_file_name("train")
    for t, frame in enumerate(infos["scene-b"]):
        frame["timestamp"] = 1_000_000 + 500_000 * t

    def rewrite(scene_b: list[dict]) -> None:
        with open(pkl, "wb") as handle:
            pickle.dump({"infos": {"scene-a": infos["scene-a"], "scene-b": scene_b}}, handle)

    rewrite(infos["scene-b"])
    assert len(OccWindows(tmp_path, "train", history=2, future=1, grid=GRID)) == 8
    rewrite(infos["scene-b"][::-1])
    with pytest.raises(DataError, match="scene 'scene-b' is not in time order: frame 1"):
        OccWindows(tmp_path, "train", history=2, future=1, grid=GRID)
    rewrite([*infos["scene-b"][:3], infos["scene-b"][2], *infos["scene-b"][3:]])
    with pytest.raises(DataError, match="scene 'scene-b' lists frame 'scene-b-tok002' more"):
        OccWindows(tmp_path, "train", history=2, future=1, grid=GRID)


def test_a_folder_or_random_bytes_as_labels_are_named_for_what_they_are(tmp_path: Path) -> None:
    write_dataset(tmp_path, {"scene-a": 2})
    with pytest.raises(DataError, match="is a folder"):
        load_labels(tmp_path / "gts", GRID)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(np.random.default_rng(0).bytes(512))
    with pytest.raises(DataError, match=r"junk\.npz is not an \.npz archive"):
        load_labels(junk, GRID)


def test_bad_arguments_and_empty_splits(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="gts"):
        OccWindows(tmp_path, "train", grid=GRID)
    write_dataset(tmp_path, {"scene-a": 5})
    with pytest.raises(InputError, match="history"):
        OccWindows(tmp_path, "train", history=0, grid=GRID)
    with pytest.raises(InputError, match="protocol"):
        OccWindows.with_protocol(tmp_path, "train", "nope", grid=GRID)
    with pytest.warns(UserWarning, match="scene-a"), pytest.raises(DataError, match="no scene"):
        OccWindows(tmp_path, "train", grid=GRID)
    with pytest.raises(DataError, match="shape"):
        OccWindows(tmp_path, "train", history=2, future=1, grid=(8, 6, 16))[0]
    with open(tmp_path / info_file_name("val"), "wb") as handle:
        pickle.dump({"infos": {}, "metadata": {}}, handle)
    with pytest.raises(DataError, match=r"split 'val' in .* has no scenes"):
        OccWindows(tmp_path, "val", grid=GRID)


def test_reads_a_synthetic_dataset(tmp_path: Path) -> None:
    from fsfnet.data.synth import generate

    grid = (48, 48, 16)
    generate(tmp_path, scenes=2, frames=9, seed=3, grid=grid, split_val=1, progress=False)
    train = OccWindows(tmp_path, "train", grid=grid)
    val = OccWindows(tmp_path, "val", grid=grid)
    assert len(train) == len(val) == 2
    with open(tmp_path / info_file_name("train"), "rb") as handle:
        infos = pickle.load(handle)["infos"]["scene-0000"]
    sample = train[1]
    np.testing.assert_allclose(sample["ego_poses"][0, :3, 3], infos[1]["ego2global_translation"])
    # the pickle's per-step future offsets, summed, are the reader's future trajectory
    offsets = np.cumsum(infos[4]["gt_ego_fut_trajs"][:4], axis=0)
    np.testing.assert_allclose(sample["future_traj"], offsets, atol=1e-4)
    assert sample["history"].shape == (4, *grid) and sample["history"].max() <= 17
