"""BEV flow with per-object motion (``bevflow.forecast(motion="instances")``): the API, the
errors, hand-made scenes with a known answer, and sane output on hostile ones."""

from __future__ import annotations

import numpy as np
import pytest

from fsfnet import bevflow
from fsfnet.errors import InputError
from fsfnet.labels import FREE, MOVABLE_CLASSES

SHAPE = (48, 56, 8)
ROAD, CAR, PEDESTRIAN, BUILDING = 11, 4, 7, 15


def frame(objects: list[tuple[int, int, int, int, int]]) -> np.ndarray:
    """Road everywhere, a building block in one corner (static structure for the ego
    estimate), and objects ``(label, v0, u0, rows, cols)`` two levels tall."""
    vol = np.full(SHAPE, FREE, np.uint8)
    vol[:, :, 0] = ROAD
    vol[2:10, 2:12, 1:6] = BUILDING
    vol[36:46, 40:52, 1:4] = BUILDING
    for label, v0, u0, rows, cols in objects:
        v0, u0 = max(v0, 0), max(u0, 0)
        vol[v0 : v0 + rows, u0 : u0 + cols, 1:3] = label
    return vol


def cells(vol: np.ndarray, label: int) -> set[tuple[int, int]]:
    return set(zip(*np.nonzero((vol[:, :, 1:3] == label).any(-1)), strict=True))


def test_a_moving_car_keeps_moving_where_the_plain_warp_parks_it() -> None:
    history = np.stack([frame([(CAR, 20, 10 + 3 * t, 4, 7)]) for t in range(3)])
    plain = bevflow.forecast(history, 3)
    movers = bevflow.forecast(history, 3, motion="instances")
    for k in range(3):
        expected = frame([(CAR, 20, 16 + 3 * (k + 1), 4, 7)])
        assert cells(movers[k], CAR) == cells(expected, CAR), k
        assert cells(plain[k], CAR) == cells(history[-1], CAR)  # the ego does not move
        # where the car was: road and free, not a hole and not a car
        np.testing.assert_array_equal(movers[k][20:24, 16:23, 0], ROAD)


def test_static_scenes_and_parked_objects_equal_the_plain_forecast() -> None:
    parked = frame([(CAR, 20, 10, 4, 7), (PEDESTRIAN, 30, 30, 1, 1)])
    history = np.stack([parked, parked, parked])
    np.testing.assert_array_equal(
        bevflow.forecast(history, 2, motion="instances"), bevflow.forecast(history, 2)
    )


def test_crossing_and_touching_objects_each_keep_their_motion() -> None:
    # a car driving along u, a pedestrian crossing along v, a second car touching the
    # building and parked there
    def scene(t: int) -> np.ndarray:
        return frame(
            [(CAR, 14, 14 + 3 * t, 4, 7), (PEDESTRIAN, 30 - 2 * t, 30, 1, 1), (CAR, 10, 2, 4, 7)]
        )

    history = np.stack([scene(t) for t in range(3)])
    out = bevflow.forecast(history, 2, motion="instances")
    for k in (0, 1):
        assert cells(out[k], PEDESTRIAN) == cells(scene(3 + k), PEDESTRIAN)
        assert cells(out[k], CAR) == cells(scene(3 + k), CAR)


def test_hostile_scenes_give_sane_deterministic_forecasts() -> None:
    rng = np.random.default_rng(3)
    history = np.full((2, *SHAPE), FREE, np.uint8)
    history[..., 0] = ROAD
    # crowded: many touching objects of every movable class, some half outside the grid,
    # in two frames that have nothing to do with each other (splits, merges, teleports)
    for t in range(2):
        for _ in range(60):
            v, u = rng.integers(-3, SHAPE[0]), rng.integers(-3, SHAPE[1])
            label = rng.choice(MOVABLE_CLASSES)
            history[
                t, max(v, 0) : v + rng.integers(1, 6), max(u, 0) : u + rng.integers(1, 6), 1:3
            ] = label
    out = bevflow.forecast(history, 4, motion="instances")
    assert out.shape == (4, *SHAPE) and out.dtype == np.uint8 and out.max() <= FREE
    np.testing.assert_array_equal(out, bevflow.forecast(history, 4, motion="instances"))
    # no object lands farther than the speed cap from any object of the last frame
    last = np.argwhere(np.isin(history[-1, :, :, 1:3], MOVABLE_CLASSES).any(-1))
    moved = np.argwhere(np.isin(out[0, :, :, 1:3], MOVABLE_CLASSES).any(-1))
    distance = np.abs(moved[:, None] - last[None]).max(-1).min(1)
    assert distance.max() <= 20 + 8  # the cap, 20 cells per frame, plus an object's size
    batch = np.stack([history, history[::-1]])
    np.testing.assert_array_equal(bevflow.forecast(batch, 4, motion="instances", threads=2)[0], out)


def test_errors_name_the_argument() -> None:
    history = np.stack([frame([]), frame([])])
    with pytest.raises(InputError, match="instances"):
        bevflow.forecast(history, 2, motion="objects")  # type: ignore[arg-type]
    ego = np.stack([np.eye(3)] * 2)
    bevflow.forecast(history[:1], 2, ego_motion=ego)  # one frame: the plain warp needs no more
    with pytest.raises(InputError, match="at least 2 frames"):
        bevflow.forecast(history[:1], 2, motion="instances", ego_motion=ego)
    out = bevflow.forecast(history, 2, motion="instances", ego_motion=ego)
    np.testing.assert_array_equal(out[0], history[-1])
