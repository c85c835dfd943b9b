"""Pictures: orientation, palette, exposed voxel faces, and files that really get written."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from fsfnet.labels import FREE, PALETTE
from fsfnet.viz import (
    SOURCES,
    bev_image,
    class_legend,
    draw_forecast,
    draw_sources,
    draw_voxels,
    source_map,
    voxel_faces,
)


def _frame() -> np.ndarray:
    return np.full((6, 5, 3), FREE, dtype=np.uint8)


def test_bev_image_is_turned_forward_up_left_left() -> None:
    volume = _frame()
    volume[5, 0, 0] = 4  # far ahead (largest x), far right (smallest y): a car
    volume[0, 4, 2] = 11  # behind, left
    volume[0, 4, 0] = 7  # below the road voxel: hidden from above
    image = bev_image(volume)
    assert image.shape == (6, 5, 3)
    np.testing.assert_allclose(image[0, -1], np.array(PALETTE[4]) / 255)  # top right
    np.testing.assert_allclose(image[-1, 0], np.array(PALETTE[11]) / 255)  # bottom left
    np.testing.assert_allclose(image[2, 2], [1.0, 1.0, 1.0])  # free is background


def test_voxel_faces_drop_shared_faces_and_bottoms() -> None:
    volume = _frame()
    volume[2, 2, 1] = 4
    quads, colors = voxel_faces(volume)
    assert quads.shape == (5, 4, 3)  # top and four sides
    np.testing.assert_allclose(colors.max(axis=0), np.array(PALETTE[4]) / 255)  # top unshaded
    volume[3, 2, 1] = 4  # a neighbour along x hides one face of each
    assert voxel_faces(volume)[0].shape[0] == 8
    assert quads[:, :, 2].min() == 1 and quads[:, :, 2].max() == 2  # in voxel units


def test_legend_lists_present_classes_only() -> None:
    volume = _frame()
    volume[0, 0, 0] = 11
    volume[1, 1, 1] = 4
    assert [p.get_label() for p in class_legend([volume])] == ["car", "driveable_surface"]


def test_source_map_names_where_each_fused_label_comes_from(tmp_path: Path) -> None:
    bev, vq, fused = _frame(), _frame(), _frame()  # (6, 5, 3), all free
    bev[0, 0, 0] = vq[0, 0, 0] = fused[0, 0, 0] = 11  # all three agree
    bev[1, 1, 0], vq[1, 1, 0], fused[1, 1, 0] = 11, 13, 11  # kept BEV flow's label
    bev[2, 2, 0], vq[2, 2, 0], fused[2, 2, 0] = 11, 13, 13  # took VQ-Mamba's
    bev[3, 3, 0], vq[3, 3, 0], fused[3, 3, 0] = 11, 13, 14  # neither: the U-Net's own
    vq[4, 4, 1] = fused[4, 4, 1] = 4  # a car only VQ-Mamba saw, kept
    names = [n for n, _ in SOURCES]
    got = source_map(bev, vq, fused)
    assert [names[got[i, i]] for i in range(5)] == [
        "both inputs agree",
        "from BEV flow",
        "from VQ-Mamba",
        "the fusion's own",
        "from VQ-Mamba",
    ]
    assert names[got[5, 0]] == "free in all three"
    truth = np.stack([fused, bev])
    path = draw_sources(np.stack([bev] * 2), np.stack([vq] * 2), np.stack([fused] * 2), truth,
                        tmp_path / "s.png")  # fmt: skip
    assert matplotlib.image.imread(path)[..., :3].std() > 0.05


def test_pictures_are_written(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frames = rng.choice([4, 11, 15, FREE], size=(3, 20, 20, 4)).astype(np.uint8)
    traj = np.array([[1.0, 0.0], [2.0, 0.2], [3.0, 0.5]], dtype=np.float32)
    path = draw_forecast(
        frames[:2],
        frames,
        {"copy": np.repeat(frames[1:2], 3, axis=0)},
        tmp_path / "f.png",
        true_traj=traj,
        pred_trajs={"copy": traj * 1.1},
        voxel_size=0.4,
    )
    image = matplotlib.image.imread(path)
    assert image.shape[0] > 400 and image.shape[1] > 600  # 3 rows x 3 columns + legend
    assert image[..., :3].std() > 0.1  # not a blank canvas
    cube = draw_voxels({"a": frames[0]}, tmp_path / "v.png", crop=10)
    assert matplotlib.image.imread(cube)[..., :3].std() > 0.05


def test_future_panels_draw_the_trajectory_in_their_own_frame(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import fsfnet.viz as viz
    from fsfnet.geometry import trajectory_in_frame, yaw_pose

    # a left turn: 2 history + 3 future poses, 3 m and 0.2 rad per frame
    poses = np.stack([yaw_pose(3.0 * t, 0.4 * t * t, 0.2 * t) for t in range(5)])
    true_traj = trajectory_in_frame(poses, 1)[2:]  # in the last history frame
    drawn: list[tuple[dict, tuple[float, float]]] = []
    real = viz.draw_bev

    def record(ax, volume, voxel_size, trajs, title, start=(0.0, 0.0)):  # type: ignore[no-untyped-def]
        drawn.append((dict(trajs), start))
        real(ax, volume, voxel_size, trajs, title, start)

    monkeypatch.setattr(viz, "draw_bev", record)
    frames = np.full((3, 20, 20, 2), FREE, np.uint8)
    draw_forecast(
        frames[:2], frames, {}, tmp_path / "f.png", true_traj=true_traj, ego_poses=poses, zoom_m=0
    )
    future_panels = [(t, s) for t, s in drawn if "true" in t]
    assert len(future_panels) == 3
    for k, (trajs, start) in enumerate(future_panels):
        seen_from_k = trajectory_in_frame(poses, 2 + k)
        # the true trajectory ends on the panel's own ego, starting where the ego was planned
        np.testing.assert_allclose(trajs["true"], seen_from_k[2 : 3 + k], atol=1e-5)
        np.testing.assert_allclose(trajs["true"][-1], [0.0, 0.0], atol=1e-5)
        np.testing.assert_allclose(start, seen_from_k[1], atol=1e-5)


def test_bad_frames_are_named_and_leave_no_figure_open(tmp_path: Path) -> None:
    import matplotlib.pyplot as plt

    from fsfnet.errors import InputError

    frames = np.full((2, 6, 5, 3), FREE, np.uint8)
    bad = frames.copy()
    bad[0, 0, 0, 0] = 200
    open_before = plt.get_fignums()
    with pytest.raises(InputError, match=r"predictions\['copy'\] must be \(T, X, Y, Z\)"):
        draw_forecast(frames, frames, {"copy": bad}, tmp_path / "f.png")
    with pytest.raises(InputError, match="future"):
        draw_forecast(frames, frames[0], {}, tmp_path / "f.png")
    with pytest.raises(InputError, match=r"volumes\['x'\]"):
        draw_voxels({"x": bad[0]}, tmp_path / "v.png")
    assert plt.get_fignums() == open_before
    assert not list(tmp_path.iterdir())
