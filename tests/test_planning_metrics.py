"""Planning metrics on hand-made trajectories and obstacle maps."""

from __future__ import annotations

import numpy as np
import pytest

from fsfnet.errors import InputError
from fsfnet.labels import FREE
from fsfnet.planning_metrics import (
    EGO_LENGTH_M,
    PlanningMetrics,
    boxes_map,
    constant_acceleration,
    constant_velocity,
    ego_collisions,
    headings,
    l2_per_step,
    obstacle_map,
    obstacles_in_reference_frame,
)

GRID = (64, 64)  # 25.6 m x 25.6 m at 0.4 m, ego at the centre
HALF = 12.8


def _cell(x: float, y: float) -> tuple[int, int]:
    return int((x + HALF) / 0.4), int((y + HALF) / 0.4)


def _obstacles(steps: int, *points: tuple[int, float, float]) -> np.ndarray:
    """(1, steps, X, Y) map with one obstacle cell per (step, x, y)."""
    out = np.zeros((1, steps, *GRID), dtype=bool)
    for step, x, y in points:
        out[(0, step, *_cell(x, y))] = True
    return out


def _straight(speed: float, steps: int = 4) -> np.ndarray:
    return np.array([[[speed * (k + 1), 0.0] for k in range(steps)]], dtype=np.float32)


def test_l2_straight_mean_up_to_t_and_at_t() -> None:
    metrics = PlanningMetrics(steps=4)
    metrics.update(_straight(1.0), _straight(1.5), None)
    report = metrics.compute()
    # per-step errors 0.5, 1.0, 1.5, 2.0 at 0.5 s, 1 s, 1.5 s, 2 s
    assert report.l2_at["1s"] == pytest.approx(1.0)
    assert report.l2_at["2s"] == pytest.approx(2.0)
    assert report.l2["1s"] == pytest.approx(0.75)
    assert report.l2["2s"] == pytest.approx(1.25)
    assert report.l2["0.5s"] == pytest.approx(0.5)
    assert report.l2["avg"] == pytest.approx(1.0)  # mean of 1 s and 2 s
    assert np.isnan(report.collision["1s"])  # no obstacle maps: not measured, not 0
    ahead = np.zeros((1, 4, 200, 200), bool)
    metrics.update(_straight(1.0), _straight(1.0), ahead)  # a measured batch: 0 of 1
    assert metrics.compute().collision["1s"] == 0.0


def test_l2_curved_against_closed_form() -> None:
    radius, step_angle = 10.0, 0.2
    angles = step_angle * np.arange(1, 5)
    arc = np.stack([radius * np.sin(angles), radius * (1 - np.cos(angles))], axis=-1)[None]
    straight = np.stack([radius * angles, np.zeros(4)], axis=-1)[None]
    distances = l2_per_step(straight, arc)
    expected = np.hypot(radius * angles - radius * np.sin(angles), radius * (1 - np.cos(angles)))
    np.testing.assert_allclose(distances[0], expected)
    metrics = PlanningMetrics(steps=4)
    metrics.update(straight, arc, None)
    metrics.update(arc, arc, None)  # a perfect sample halves the mean
    assert metrics.compute().l2_at["2s"] == pytest.approx(expected[3] / 2)


def test_box_on_the_path_collides_box_beside_does_not() -> None:
    pred = _straight(2.0)  # 2, 4, 6, 8 m ahead
    gt = np.zeros_like(pred)  # ground truth stands still: never reaches the obstacles
    on_path = _obstacles(4, (2, 6.0 + 2.2, 0.0))  # just inside the box front (6 + 0.5 + 2.04)
    beside = _obstacles(4, (2, 6.0, 1.3))  # 1.3 m to the left, the box is 0.925 m wide
    assert ego_collisions(pred, on_path).tolist() == [[False, False, True, False]]
    assert not ego_collisions(pred, beside).any()
    metrics = PlanningMetrics(steps=4)
    metrics.update(pred, gt, on_path)
    report = metrics.compute()
    assert report.collision_at["1.5s"] == pytest.approx(100.0)
    assert report.collision_at["1s"] == 0.0
    assert report.collision["2s"] == pytest.approx(25.0)  # one of four steps


def test_reference_box_is_shifted_in_whole_cells_and_clipped_as_uniad_does() -> None:
    # an 8 x 8 map at 0.5 m: the box at the origin covers cells x 1..7, y 2..5 (centres
    # -1.25..1.75 along, -0.75..0.75 across: 4.084 x 1.85 m, centre 0.5 m ahead)
    def hit(traj_xy: tuple[float, float], cell: tuple[int, int], box: str) -> bool:
        obstacles = np.zeros((1, 1, 8, 8), bool)
        obstacles[(0, 0, *cell)] = True
        traj = np.array([[traj_xy]], dtype=np.float64)
        return bool(ego_collisions(traj, obstacles, voxel_size=0.5, box=box)[0, 0])

    # 0.3 m aside is 0.6 cell: truncated, the reference box stays on cells y 2..5, while the
    # box at the exact point covers the centres within -0.625..1.225 m, cells y 3..5
    assert hit((0.0, 0.3), (4, 2), "reference") and not hit((0.0, 0.3), (4, 2), "axis-aligned")
    # 5 m ahead the box has left the map: the reference clips it onto the last row
    assert hit((5.0, 0.0), (7, 3), "reference") and not hit((5.0, 0.0), (7, 3), "axis-aligned")
    # on the grid the two agree: one cell (0.5 m) ahead moves the box to cells x 2..8
    for cell in [(1, 3), (2, 3), (7, 5), (7, 6)]:
        assert hit((0.5, 0.0), cell, "reference") == hit((0.5, 0.0), cell, "axis-aligned")
    with pytest.raises(InputError, match="box must be one of"):
        ego_collisions(np.zeros((1, 1, 2)), np.zeros((1, 1, 8, 8), bool), box="square")


def test_rotated_ego_follows_the_heading() -> None:
    # driving along +y (a left turn completed): heading pi/2
    pred = np.array([[[0.0, 2.0], [0.0, 4.0], [0.0, 6.0], [0.0, 8.0]]])
    assert headings(pred)[0] == pytest.approx([np.pi / 2] * 4)
    ahead = _obstacles(4, (1, 0.0, 4.0 + 2.3))  # 2.3 m ahead along y: inside only if rotated
    aside = _obstacles(4, (1, 1.8, 4.0))  # 1.8 m to the side along x: inside only unrotated
    assert ego_collisions(pred, ahead)[0, 1]
    assert not ego_collisions(pred, aside)[0, 1]
    assert not ego_collisions(pred, ahead, box="axis-aligned")[0, 1]
    assert ego_collisions(pred, aside, box="axis-aligned")[0, 1]


def test_heading_kept_when_standing_still() -> None:
    traj = np.array([[[1.0, 1.0], [1.0, 1.0], [1.0, 1.01]]])
    np.testing.assert_allclose(headings(traj)[0], [np.pi / 4] * 3)


def test_steps_where_ground_truth_collides_are_excluded() -> None:
    pred = _straight(2.0)
    gt = _straight(2.0)  # same path: every collision of pred is one of gt as well
    obstacles = _obstacles(4, (3, 8.0, 0.0))
    other = np.zeros_like(obstacles)
    other[(0, 3, *_cell(8.0, 0.0))] = True
    metrics = PlanningMetrics(steps=4)
    metrics.update(pred, gt, obstacles)  # excluded: gt hits at step 4
    metrics.update(pred, np.zeros_like(gt), other)  # counted: gt stands still
    report = metrics.compute()
    assert report.excluded_steps == [0, 0, 0, 1]
    assert report.samples == 2
    # one counted collision at 2 s over two samples (excluded samples stay in the count)
    assert report.collision_at["2s"] == pytest.approx(50.0)


def test_obstacle_and_agent_box_maps() -> None:
    volume = np.full((3, 2, 4), FREE, dtype=np.uint8)
    volume[0, 0, 0] = 11  # road: not an obstacle
    volume[1, 0, 3] = 4  # car
    volume[2, 1, 0] = 15  # manmade
    assert obstacle_map(volume).tolist() == [[False, False], [True, False], [False, True]]
    boxes = np.array([[[0.0, 0.0, 0.0, EGO_LENGTH_M, 1.0], [np.nan] * 5]])
    bev = boxes_map(boxes, GRID)
    xs = np.nonzero(bev[0].any(axis=1))[0]
    ys = np.nonzero(bev[0].any(axis=0))[0]
    assert len(xs) == 10 and len(ys) == 2  # 4.08 m x 1 m at 0.4 m cells
    with pytest.raises(InputError, match="boxes"):
        boxes_map(np.zeros((2, 4)), GRID)


def test_future_obstacles_are_seen_from_the_trajectory_frame() -> None:
    from fsfnet.geometry import yaw_pose

    # the ego drives along global y at 2 m per frame, its frame turned a quarter from the
    # global one (its x axis is global y); a pole stands still at global (3, 2), 4 m ahead
    # and 3 m to the right of the reference (last history) pose at global (0, -2)
    poses = np.stack([yaw_pose(0.0, 2.0 * t - 2.0, np.pi / 2) for t in range(5)])[None]
    pole_world = np.array([3.0, 2.0, 0.0, 1.0])
    frames = np.zeros((1, 4, *GRID), bool)
    for t in range(4):  # stored as Occ3D stores it: in each frame's own ego coordinates
        x, y = (np.linalg.inv(poses[0, t + 1]) @ pole_world)[:2]
        frames[(0, t, *_cell(x, y))] = True
    seen = obstacles_in_reference_frame(frames, poses)
    for t in range(4):  # the same reference-frame cell at every step
        assert np.argwhere(seen[0, t]).tolist() == [list(_cell(4.0, -3.0))]
    # a plan that steps onto the pole at step 2 collides there, and only there
    plan = np.array([[[2.0, 0.0], [4.0, -3.0], [6.0, 0.0], [8.0, 0.0]]])
    assert ego_collisions(plan, seen, box="axis-aligned").tolist() == [[False, True, False, False]]
    with pytest.raises(InputError, match="poses"):
        obstacles_in_reference_frame(frames, poses[:, :4])


def test_constant_velocity_baseline() -> None:
    history = np.array([[[-3.0, -0.5], [-2.0, 0.0], [-1.0, 0.0], [0.0, 0.0]]])
    np.testing.assert_allclose(constant_velocity(history, 3)[0], [[1, 0], [2, 0], [3, 0]])
    np.testing.assert_allclose(constant_velocity(history[:, -1:], 2), np.zeros((1, 2, 2)))


def test_constant_acceleration_baseline() -> None:
    # braking: displacements 3, 2, 1 m -> 0 m, then -1 m (the rule does not stop at zero)
    history = np.array([[[-6.0, 0.0], [-3.0, 0.0], [-1.0, 0.0], [0.0, 0.0]]])
    np.testing.assert_allclose(constant_acceleration(history, 2)[0], [[0, 0], [-1, 0]])
    np.testing.assert_allclose(
        constant_acceleration(history[:, -2:], 2), constant_velocity(history[:, -2:], 2)
    )


def test_bad_trajectories_are_refused() -> None:
    with pytest.raises(InputError, match="trajectory"):
        l2_per_step(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(InputError, match="NaN"):
        l2_per_step(np.full((1, 4, 2), np.nan), np.zeros((1, 4, 2)))
    with pytest.raises(InputError, match="steps"):
        PlanningMetrics(steps=3).update(np.zeros((1, 4, 2)), np.zeros((1, 4, 2)), None)


def _devices() -> list[str]:
    import torch

    return ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", _devices())
def test_torch_tensors_are_accepted(device: str) -> None:
    import torch

    pred, gt = _straight(2.0), _straight(2.5)
    obstacles = _obstacles(4, (1, 4.0, 0.0))
    pred_t = torch.tensor(pred, device=device, requires_grad=True)  # np.asarray refuses grad
    gt_t, obstacles_t = torch.tensor(gt, device=device), torch.tensor(obstacles, device=device)
    np.testing.assert_allclose(l2_per_step(pred_t, gt_t), l2_per_step(pred, gt))
    np.testing.assert_array_equal(
        ego_collisions(pred_t, obstacles_t), ego_collisions(pred, obstacles)
    )
    np.testing.assert_allclose(headings(pred_t), headings(pred))
    np.testing.assert_allclose(constant_velocity(pred_t, 3), constant_velocity(pred, 3))
    volume = np.random.default_rng(1).integers(0, FREE + 1, (2, 6, 5, 4)).astype(np.uint8)
    np.testing.assert_array_equal(
        obstacle_map(torch.from_numpy(volume).to(device)), obstacle_map(volume)
    )
    boxes = np.array([[[1.0, 0.5, 0.3, 4.0, 2.0]]])
    np.testing.assert_array_equal(
        boxes_map(torch.tensor(boxes, device=device, requires_grad=True), GRID),
        boxes_map(boxes, GRID),
    )
    metrics = PlanningMetrics(steps=4)
    metrics.update(pred_t, gt_t, obstacles_t)
    reference = PlanningMetrics(steps=4)
    reference.update(pred, gt, obstacles)
    assert metrics.compute().to_dict() == reference.compute().to_dict()
