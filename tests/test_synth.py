"""The synthetic driving world: layout, determinism, classes, masks, motion, traffic."""

from __future__ import annotations

import itertools
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from fsfnet.cli import main as cli_main
from fsfnet.data.occ3d import info_file_name
from fsfnet.data.synth import SynthConfig, generate, make_scene
from fsfnet.data.synth.agents import make_agents
from fsfnet.data.synth.ego import EGO_LENGTH, EGO_WIDTH, V_MAX, drive, ego_poses, plan_route
from fsfnet.data.synth.sensors import Sensors
from fsfnet.data.synth.stats import copy_last_scores, label_counts, real_distribution, tv_distance
from fsfnet.data.synth.town import make_town, render_town
from fsfnet.data.synth.writer import split_sizes
from fsfnet.errors import InputError
from fsfnet.geometry import homography_from_motion, relative_motion
from fsfnet.labels import FREE, MOVABLE_CLASSES

SMALL = (48, 48, 16)
CLEAN = {
    "border_noise": 0.0,
    "flicker": 0.0,
    "holes": 0.0,
    "occlusion": False,
    "hills": 0.0,
    "roughness": 0.0,
}


def files_of(root: Path) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for path in sorted((root / "gts").rglob("labels.npz")):
        with np.load(path) as npz:
            out[str(path.relative_to(root))] = {key: npz[key] for key in npz.files}
    return out


def test_layout_and_determinism(tmp_path: Path) -> None:
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        generate(
            tmp_path / name, scenes=2, frames=5, seed=seed, grid=SMALL, split_val=1, progress=False
        )
    a, b, c = (files_of(tmp_path / n) for n in "abc")
    assert a.keys() == b.keys() and len(a) == 10
    for key in a:
        for array in ("semantics", "mask_lidar", "mask_camera"):
            np.testing.assert_array_equal(a[key][array], b[key][array])
    assert a.keys() != c.keys()
    for arrays in a.values():
        assert set(arrays) == {"semantics", "mask_lidar", "mask_camera"}
        assert all(v.dtype == np.uint8 and v.shape == SMALL for v in arrays.values())
        assert arrays["semantics"].max() <= FREE and arrays["mask_camera"].max() <= 1
    for split, scene in (("train", "scene-0000"), ("val", "scene-0001")):
        with open(tmp_path / "a" / info_file_name(split), "rb") as handle:
            infos = pickle.load(handle)["infos"]
        assert list(infos) == [scene] and len(infos[scene]) == 5
        for frame in infos[scene]:
            assert (tmp_path / "a" / "gts" / scene / frame["token"] / "labels.npz").is_file()
            assert len(frame["ego2global_translation"]) == 3
            assert np.isclose(np.linalg.norm(frame["ego2global_rotation"]), 1.0)
            assert frame["gt_ego_fut_trajs"].shape == (6, 2) and sum(frame["pose_mode"]) == 1


def test_a_test_split_follows_val_and_is_written_only_when_asked(tmp_path: Path) -> None:
    assert split_sizes(10) == (8, 2, 0)
    assert split_sizes(10, split_test=3) == (6, 1, 3)  # a fifth of the 7 left
    assert split_sizes(5, 1, 2) == (2, 1, 2)
    with pytest.raises(InputError, match="split_test"):
        split_sizes(3, split_test=4)
    with pytest.raises(InputError, match="split_val"):
        split_sizes(3, 2, 2)
    generate(
        tmp_path / "t",
        scenes=4,
        frames=2,
        seed=1,
        grid=SMALL,
        split_val=1,
        split_test=2,
        progress=False,
    )
    scenes = {}
    for split in ("train", "val", "test"):
        with open(tmp_path / "t" / info_file_name(split), "rb") as handle:
            scenes[split] = list(pickle.load(handle)["infos"])
    assert scenes == {
        "train": ["scene-0000"],
        "val": ["scene-0001"],
        "test": ["scene-0002", "scene-0003"],
    }
    generate(tmp_path / "n", scenes=2, frames=2, seed=1, grid=SMALL, progress=False)
    assert not (tmp_path / "n" / info_file_name("test")).exists()
    # a second dataset into the same folder is refused: two datasets never mix
    with pytest.raises(InputError, match="already holds a dataset"):
        generate(tmp_path / "t", scenes=2, frames=3, seed=1, grid=(8, 8, 4), progress=False)
    # overwrite replaces it whole: without a test split, the old one (whose scenes are now
    # val) is gone, and no frame of the old dataset is left in gts/
    old_frames = set((tmp_path / "t" / "gts").rglob("labels.npz"))
    generate(
        tmp_path / "t",
        scenes=4,
        frames=2,
        seed=2,
        grid=SMALL,
        split_val=1,
        progress=False,
        overwrite=True,
    )
    assert not (tmp_path / "t" / info_file_name("test")).exists()
    new_frames = set((tmp_path / "t" / "gts").rglob("labels.npz"))
    assert len(new_frames) == 8 and not new_frames & old_frames
    # a folder holding another dataset's pickles is refused before anything is written
    foreign = tmp_path / "n" / info_file_name("val")
    with open(foreign, "wb") as handle:
        pickle.dump({"infos": {}, "metadata": {"version": "someone else's"}}, handle)
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "n").rglob("*") if p.is_file()}
    with pytest.raises(InputError, match="not from fsfnet synth"):
        generate(
            tmp_path / "n", scenes=2, frames=2, seed=1, grid=SMALL, progress=False, overwrite=True
        )
    after = {p: p.stat().st_mtime_ns for p in (tmp_path / "n").rglob("*") if p.is_file()}
    assert after == before


def test_bad_arguments() -> None:
    with pytest.raises(InputError, match="scenes"):
        generate("/nonexistent", scenes=0)
    with pytest.raises(InputError, match="knob"):
        generate("/nonexistent", scenes=1, frames=2, colour="red")
    with pytest.raises(InputError, match="flicker"):
        generate("/nonexistent", scenes=1, frames=2, flicker=2.0)
    with pytest.raises(InputError, match=r"at most 1024 x 1024 x 64 voxels"):
        generate("/nonexistent", scenes=1, frames=2, grid=(32, 32, 300))


def test_every_class_appears_and_most_voxels_are_free() -> None:
    counts = np.zeros(FREE + 1, np.int64)
    for seed in range(8):  # 24 frames at the real grid size
        scene = make_scene(np.random.default_rng([11, seed]), 3, SynthConfig())
        counts += label_counts(scene.semantics)
    missing = [c for c in range(FREE) if counts[c] == 0]
    assert not missing, f"classes never generated: {missing}"
    assert counts[FREE] / counts.sum() > 0.7
    assert tv_distance(counts) < 0.3  # the distance to real Occ3D (0 = identical)


def brute_force_visibility(frame: np.ndarray, height: float) -> np.ndarray:
    """A voxel is visible when a straight ray from the sensor reaches one of 27 points in it
    without crossing any other occupied voxel (plain NumPy ray marching)."""
    size = frame.shape
    steps = np.linspace(0, 1, 160)[:-1]
    offsets = np.array(np.meshgrid(*[[-0.15, 0, 0.15]] * 3, indexing="ij")).reshape(3, -1).T
    sensor = np.array([0.0, 0.0, height])
    visible = np.zeros(size, bool)
    for i, j, k in np.ndindex(size):
        centre = np.array(
            [0.4 * (i + 0.5) - size[0] * 0.2, 0.4 * (j + 0.5) - size[1] * 0.2, 0.4 * (k + 0.5) - 1]
        )
        points = (
            sensor + steps[None, :, None] * (centre + offsets - sensor)[:, None, :]
        )  # (27, S, 3)
        ii = np.floor(points[..., 0] / 0.4 + size[0] / 2).astype(int)
        jj = np.floor(points[..., 1] / 0.4 + size[1] / 2).astype(int)
        kk = np.floor((points[..., 2] + 1) / 0.4).astype(int)
        inside = (kk >= 0) & (kk < size[2])
        blocked = np.zeros(ii.shape, bool)
        blocked[inside] = frame[ii[inside], jj[inside], kk[inside]] != FREE
        blocked &= ~((ii == i) & (jj == j) & (kk == k))
        visible[i, j, k] = (~blocked.any(axis=1)).any()
    return visible


def test_masks_agree_with_brute_force_ray_casting() -> None:
    grid = (20, 20, 16)
    frame = np.full(grid, FREE, np.uint8)
    frame[:, :, 1:3] = 11  # ground, two voxels thick
    frame[14:16, 3:17, 3:12] = 15  # a wall ahead
    frame[4:7, 12:15, 3:7] = 4  # a car behind on the left
    frame[8:10, 3:5, 3:14] = 16  # a tall tree trunk on the right
    sensors = Sensors(grid)
    lidar, camera = sensors.masks(frame)
    ours = sensors.line_of_sight(frame, sensors.camera_height)
    reference = brute_force_visibility(frame, sensors.camera_height)
    occupied = frame != FREE
    assert (ours == reference).mean() > 0.95
    assert (ours == reference)[occupied].mean() > 0.9
    assert not camera[17:, 6:14, 3:10].any() and not lidar[17:, 6:14, 3:10].any()  # behind the wall
    assert camera[14, 8:12, 4:8].all()  # the wall's face
    assert not camera[:, :, 1].any()  # the lower ground layer is buried
    assert not camera[
        9:11, 9:11, 2
    ].any()  # the ground at the ego's feet is out of the camera's view
    assert lidar.sum() < camera.sum() + ours.sum()  # lidar beams are sparse, not everything


def test_frames_move_with_the_ego_poses() -> None:
    """On a static, noise-free world, warping frame t by the pose change gives frame t + 1."""
    scene = make_scene(
        np.random.default_rng([2, 0]),
        8,
        SynthConfig(grid=(96, 96, 16), density=0.0, pose_jitter_deg=0.0, **CLEAN),
    )
    static = np.isin(scene.semantics, (*MOVABLE_CLASSES, 0, 8))  # drop agents and props
    semantics = np.where(static, FREE, scene.semantics)
    occupied = semantics != FREE
    top = semantics.shape[3] - 1 - np.argmax(occupied[..., ::-1], axis=3)
    bev = np.take_along_axis(semantics, top[..., None], 3)[..., 0]  # (T, X, Y) top labels
    moved = 0
    for t in range(len(bev) - 1):
        rel = relative_motion(scene.poses[t], scene.poses[t + 1])
        if np.hypot(*rel[:2, 3]) < 1.0:
            continue
        moved += 1
        h = homography_from_motion(rel, (96, 96))
        warped = cv2.warpPerspective(bev[t], h, (96, 96), flags=cv2.INTER_NEAREST, borderValue=255)
        valid = (warped != 255) & (warped != FREE) & (bev[t + 1] != FREE)
        assert (warped[valid] == bev[t + 1][valid]).mean() > 0.9
        assert (bev[t][valid] == bev[t + 1][valid]).mean() < (
            warped[valid] == bev[t + 1][valid]
        ).mean()
    assert moved >= 2


def test_the_ego_drives_brakes_stops_and_turns_on_roads() -> None:
    stops = turns = 0
    for seed in range(8):
        rng = np.random.default_rng(seed)
        town = make_town(rng, 400)
        route = plan_route(town, rng, 250)
        s = drive(route, rng, 40)
        speed = np.diff(s) / 0.5
        assert speed.min() >= 0 and speed.max() <= V_MAX + 1e-6
        assert np.abs(np.diff(speed)).max() / 0.5 <= 4.0 + 1e-6  # within the brake limit
        stops += bool((speed < 0.1).any())
        _, yaw = route.at(s)
        turns += bool(np.abs(yaw[-1] - yaw[0]) > np.deg2rad(45))
        xy, _ = route.at(np.linspace(0, s[-1], 200))
        on_road = np.zeros(len(xy), bool)
        for road in town.roads:
            on_road |= road.distance(xy[:, 0], xy[:, 1]).diagonal() < road.halfwidth
        assert on_road.all()
    assert stops >= 2 and turns >= 2


def test_traffic_never_overlaps() -> None:
    rng = np.random.default_rng(4)
    frames = 12
    town = make_town(rng, 200)
    route = plan_route(town, rng, 120)
    s = drive(route, rng, frames)
    xy, yaw = route.at(s)
    bounds = (xy[:, 0].min() - 40, xy[:, 1].min() - 40, xy[:, 0].max() + 40, xy[:, 1].max() + 40)
    world = render_town(town, bounds, 16, rng)
    poses = ego_poses(route, s, world, rng)
    ego = np.concatenate([xy, yaw[:, None]], axis=1)
    agents = make_agents(town, world, ego, rng, frames)
    assert {a.label for a in agents} >= {4, 7}
    moving = [a for a in agents if np.hypot(*(a.track[-1, :2] - a.track[0, :2])) > 3]
    assert len(moving) >= 5
    # rasterise every box on a 0.2 m grid around the ego (shrunk by 0.1 m) and count covers
    for t in range(0, frames, 3):
        cover = np.zeros((400, 400), np.int32)
        owners = np.zeros((400, 400), np.int64) - 1
        centre = poses[t, :2, 3]
        gx = centre[0] - 40 + 0.2 * (np.arange(400) + 0.5)
        gy = centre[1] - 40 + 0.2 * (np.arange(400) + 0.5)
        boxes = [(a.track[t], a.size[:2], a.group) for a in agents]
        boxes.append((ego[t], (EGO_LENGTH, EGO_WIDTH), -1))
        for (x, y, heading), (length, width), group in boxes:
            dx, dy = gx[:, None] - x, gy[None, :] - y
            along = np.cos(heading) * dx + np.sin(heading) * dy
            side = -np.sin(heading) * dx + np.cos(heading) * dy
            inside = (np.abs(along) < length / 2 - 0.1) & (np.abs(side) < width / 2 - 0.1)
            inside &= owners != group  # a truck may touch its own trailer
            cover += inside
            owners[inside] = group
        assert cover.max() <= 1, f"overlapping boxes at frame {t}"


def test_imperfection_knobs_make_it_harder() -> None:
    def score(**knobs: object) -> tuple[float, float, np.ndarray]:
        scene = make_scene(
            np.random.default_rng([9, 1]), 6, SynthConfig(grid=(64, 64, 16), **knobs)
        )  # type: ignore[arg-type]
        frames = scene.semantics
        return (*copy_last_scores(itertools.pairwise(frames)), label_counts(frames))

    clean_iou, _, clean_counts = score(**CLEAN)
    noisy_iou, _, _ = score()
    assert noisy_iou < clean_iou
    _, _, flickering = score(**{**CLEAN, "flicker": 1.0})
    assert flickering[7] == 0 and clean_counts[7] > 0  # no pedestrian survives flicker 1
    _, _, open_world = score(**{**CLEAN, "hills": 0.8})
    assert open_world[FREE] > 0


def test_stats_on_hand_cases() -> None:
    real = np.append(np.round(real_distribution() * 1e6), 5e6).astype(np.int64)
    assert tv_distance(real) < 1e-5
    only_cars = np.zeros(FREE + 1, np.int64)
    only_cars[4] = 10
    assert np.isclose(tv_distance(only_cars), 1 - real_distribution()[4])
    last = np.array([4, 4, 17, 11, 17], np.uint8)
    target = np.array([4, 17, 4, 11, 17], np.uint8)
    iou, miou = copy_last_scores([(last, target)])
    assert np.isclose(iou, 100 * 2 / 4)  # occupied: TP 2 (4, 11), union 4
    # OccWorld protocol: car 1/3, driveable 1, the 15 classes absent from the target 1 each
    assert np.isclose(miou, 100 * (1 / 3 + 16) / 17)
    # a target without any class: no NaN (and no RuntimeWarning, which pytest makes an error)
    iou, miou = copy_last_scores([(np.full(4, FREE, np.uint8), np.full(4, FREE, np.uint8))])
    assert (iou, miou) == (100.0, 100.0)
    assert all(np.isnan(copy_last_scores([])))


def test_cli_writes_a_dataset(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = cli_main(
        [
            "synth",
            "--out",
            str(tmp_path),
            "--scenes",
            "2",
            "--frames",
            "4",
            "--grid",
            "32",
            "32",
            "16",
            "--seed",
            "1",
            "--stats",
            "--clean",
        ]
    )
    assert code == 0
    assert (tmp_path / info_file_name("val")).is_file() and (
        tmp_path / info_file_name("train")
    ).is_file()
    printed = capsys.readouterr().out
    assert "TV distance" in printed and "Copy-Paste Next-1 IoU" in printed
    assert "(occworld protocol" in printed
    one = ["synth", "--out", str(tmp_path / "one"), "--scenes", "1", "--frames", "2"]
    code = cli_main([*one, "--grid", "16", "16", "16", "--stats", "--clean"])
    assert code == 0
    captured = capsys.readouterr()
    assert "split 'val' has no scenes" in captured.err
    assert "val: no scenes" in captured.out
    assert "train: 1 scenes" in captured.out and "occworld protocol" in captured.out
    assert cli_main(["synth", "--out", str(tmp_path), "--scenes", "0"]) == 2
    assert "--scenes" in capsys.readouterr().err
