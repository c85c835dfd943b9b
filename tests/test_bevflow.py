"""The BEV-flow engine against OpenCV, plain NumPy references and scenes of known motion."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from fsfnet import bevflow
from fsfnet.errors import InputError
from fsfnet.geometry import homography_from_motion, yaw_pose
from fsfnet.labels import MOVABLE_CLASSES
from fsfnet.testing import drive

FREE = 17
VOXEL = 0.4


# --- references -------------------------------------------------------------------------


def height_map_reference(vol: np.ndarray) -> np.ndarray:
    """Plain loops: 1 + index of the highest non-free voxel, 0 for an empty column."""
    out = np.zeros(vol.shape[:-1], np.uint8)
    for index in np.ndindex(*vol.shape[:-1]):
        column = vol[index]
        occupied = np.nonzero(column != FREE)[0]
        out[index] = occupied[-1] + 1 if len(occupied) else 0
    return out


def warp_reference(vol: np.ndarray, h: np.ndarray, border: int = cv2.BORDER_CONSTANT) -> np.ndarray:
    """cv2.warpPerspective, nearest neighbour, border 17 (or ``border``), slice by slice."""
    rows, cols, levels = vol.shape
    slices = [
        cv2.warpPerspective(
            np.ascontiguousarray(vol[:, :, k]),
            h,
            (cols, rows),
            flags=cv2.INTER_NEAREST,
            borderMode=border,
            borderValue=FREE,
        )
        for k in range(levels)
    ]
    return np.stack(slices, axis=-1)


def near_ties(h: np.ndarray, rows: int, cols: int, margin: float = 1e-4) -> np.ndarray:
    """Output cells whose source ``H^-1 p`` lies within ``margin`` of a rounding tie (k + 0.5).

    There the nearest source cell depends on the arithmetic: OpenCV 5 computes warp
    coordinates in float32 (errors near 1e-5 cells), the engine in float64 as OpenCV 4 did.
    """
    v, u = np.mgrid[0:rows, 0:cols]
    q = np.linalg.inv(h) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    frac = np.abs(np.mod(q[:2] / q[2], 1.0) - 0.5)
    return (frac < margin).any(axis=0).reshape(rows, cols)


def grid_error(a: np.ndarray, b: np.ndarray, rows: int, cols: int) -> float:
    """Mean distance, in cells, between the images of every grid cell under a and b."""
    v, u = np.mgrid[0:rows, 0:cols]
    p = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    pa, pb = a @ p, b @ p
    return float(np.linalg.norm(pa[:2] / pa[2] - pb[:2] / pb[2], axis=0).mean())


def random_labels(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    return rng.integers(0, 18, size=shape, dtype=np.uint8)


@pytest.fixture(scope="module")
def drives() -> list[tuple[np.ndarray, np.ndarray]]:
    """Drives through static boxes (:data:`fsfnet.testing.BOX_WORLD`) and their true motion."""
    return [drive(seed, frames=6) for seed in range(4)]


# --- height maps and flow ----------------------------------------------------------------


def test_height_map_matches_plain_loops() -> None:
    rng = np.random.default_rng(0)
    vol = np.where(rng.random((2, 7, 9, 5)) < 0.7, FREE, rng.integers(0, 17, (2, 7, 9, 5)))
    vol = vol.astype(np.uint8)
    np.testing.assert_array_equal(bevflow.height_map(vol), height_map_reference(vol))
    np.testing.assert_array_equal(bevflow.height_map(vol[1]), height_map_reference(vol[1]))


def test_height_map_of_hand_made_columns() -> None:
    vol = np.full((1, 3, 4), FREE, np.uint8)
    vol[0, 1, 0] = 11  # ground only
    vol[0, 2, [0, 3]] = [11, 15]  # overhang over a gap
    np.testing.assert_array_equal(bevflow.height_map(vol), [[0, 1, 4]])


def test_non_contiguous_input_is_copied() -> None:
    rng = np.random.default_rng(1)
    vol = random_labels(rng, (12, 10, 6))
    for view in (vol[::2], vol[:, ::-1], np.asfortranarray(vol), vol.transpose(1, 0, 2)):
        np.testing.assert_array_equal(
            bevflow.height_map(view), bevflow.height_map(np.ascontiguousarray(view))
        )


def test_flow_is_hp_minus_p() -> None:
    h = np.array([[0.99, -0.05, 3.0], [0.05, 0.99, -2.0], [1e-4, 0.0, 1.0]])
    f = bevflow.flow(h, (5, 7, 16))
    assert f.shape == (5, 7, 2) and f.dtype == np.float32
    for i in range(5):
        for j in range(7):
            q = h @ [j, i, 1.0]
            np.testing.assert_allclose(f[i, j], [q[0] / q[2] - j, q[1] / q[2] - i], atol=1e-4)


# --- RANSAC against OpenCV ---------------------------------------------------------------


def test_find_homography_agrees_with_opencv() -> None:
    rng = np.random.default_rng(2)
    truth = np.array([[0.97, -0.2, 14.0], [0.21, 0.98, -6.0], [2e-4, -1e-4, 1.0]])
    src = rng.uniform(0, 200, (120, 2))
    projected = np.c_[src, np.ones(len(src))] @ truth.T
    dst = projected[:, :2] / projected[:, 2:] + rng.normal(0, 0.3, (120, 2))
    outliers = rng.random(120) < 0.4
    dst[outliers] += rng.uniform(15, 60, (outliers.sum(), 2)) * rng.choice(
        [-1, 1], (outliers.sum(), 2)
    )

    h, mask = bevflow.find_homography(src, dst, ransac_threshold=3.0)
    h_cv, mask_cv = cv2.findHomography(
        src.astype(np.float32), dst.astype(np.float32), cv2.RANSAC, 3.0
    )

    assert mask.dtype == bool and mask.shape == (120,)
    np.testing.assert_array_equal(mask, mask_cv.ravel() == 1)
    np.testing.assert_array_equal(mask, ~outliers)
    assert h[2, 2] == pytest.approx(1.0)
    for p in src[mask]:
        a, b = h @ [*p, 1.0], h_cv @ [*p, 1.0]
        assert np.linalg.norm(a[:2] / a[2] - b[:2] / b[2]) < 0.05


def test_find_homography_is_deterministic_for_a_seed() -> None:
    rng = np.random.default_rng(3)
    src = rng.uniform(0, 100, (60, 2))
    dst = src + np.array([4.0, -3.0])
    dst[::2] = rng.uniform(0, 100, (30, 2))
    first = bevflow.find_homography(src, dst, seed=7)
    second = bevflow.find_homography(src, dst, seed=7)
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])
    np.testing.assert_allclose(first[0], [[1, 0, 4], [0, 1, -3], [0, 0, 1]], atol=1e-6)


# --- warping against OpenCV --------------------------------------------------------------


@pytest.mark.parametrize(
    "h",
    [
        np.eye(3),
        np.array([[1.0, 0.0, 3.0], [0.0, 1.0, -2.0], [0.0, 0.0, 1.0]]),
        np.array([[0.9613, -0.2756, 9.31], [0.2756, 0.9613, -4.13], [0.0, 0.0, 1.0]]),
        np.array([[1.02, 0.07, -3.3], [-0.05, 0.97, 5.9], [4e-4, -3e-4, 1.0]]),
    ],
)
def test_warp_equals_opencv_slice_by_slice(h: np.ndarray) -> None:
    # (matrices without exact k + 0.5 ties, where OpenCV versions round differently)
    vol = random_labels(np.random.default_rng(4), (37, 45, 6))
    np.testing.assert_array_equal(bevflow.warp(vol, h), warp_reference(vol, h))


def test_an_extended_warp_is_opencvs_replicated_border_with_the_movers_free() -> None:
    vol = random_labels(np.random.default_rng(5), (37, 45, 6))
    h = np.array([[0.9613, -0.2756, 9.31], [0.2756, 0.9613, -4.13], [0.0, 0.0, 1.0]])
    inside = bevflow.warp(np.zeros((37, 45, 1), np.uint8), h)[..., 0] != FREE
    replicated = warp_reference(vol, h, cv2.BORDER_REPLICATE)
    expected = np.where(inside[..., None] | ~np.isin(replicated, MOVABLE_CLASSES), replicated, FREE)
    np.testing.assert_array_equal(bevflow.warp(vol, h, edge="extend"), expected)
    assert (expected[~inside] != FREE).any()


def test_warp_of_a_batch_warps_every_frame() -> None:
    vols = random_labels(np.random.default_rng(5), (3, 20, 24, 16))
    h = np.array([[0.99, -0.1, 2.5], [0.1, 0.99, 1.2], [0.0, 0.0, 1.0]])
    out = bevflow.warp(vols, h)
    for frame, warped in zip(vols, out, strict=True):
        np.testing.assert_array_equal(warped, warp_reference(frame, h))


# --- estimates on scenes of known ego motion --------------------------------------------


@pytest.mark.parametrize("model", [None, "homography", "rigid"])
def test_estimate_homography_recovers_the_ego_motion(
    drives: list[tuple[np.ndarray, np.ndarray]], model: str | None
) -> None:
    for frames, truth in drives:
        maps = bevflow.height_map(frames)
        if model is None:  # the default: the paper's general homography
            h, ratio = bevflow.estimate_homography(maps[-2], maps[-1])
        else:
            h, ratio = bevflow.estimate_homography(maps[-2], maps[-1], model=model)  # type: ignore[arg-type]
        assert grid_error(h, truth[-1], 200, 200) < 0.5
        assert 0.3 < ratio <= 1.0


def test_default_model_is_the_general_homography(
    drives: list[tuple[np.ndarray, np.ndarray]],
) -> None:
    frames, _ = drives[2]
    maps = bevflow.height_map(frames[-2:])
    default, _ = bevflow.estimate_homography(maps[0], maps[1])
    general, _ = bevflow.estimate_homography(maps[0], maps[1], model="homography")
    rigid, _ = bevflow.estimate_homography(maps[0], maps[1], model="rigid")
    np.testing.assert_array_equal(default, general)
    assert np.abs(general[2, :2]).max() > 0.0  # perspective entries are estimated
    # the rigid model: a rotation (orthonormal linear part) and a translation
    np.testing.assert_allclose(rigid[:2, :2] @ rigid[:2, :2].T, np.eye(2), atol=1e-9)
    np.testing.assert_array_equal(rigid[2], [0.0, 0.0, 1.0])


@pytest.mark.parametrize("model", ["homography", "rigid"])
def test_estimate_on_a_small_grid(model: str) -> None:
    frames, truth = drive(11, frames=2, shape=(96, 96, 16))
    maps = bevflow.height_map(frames)
    h, _ = bevflow.estimate_homography(maps[0], maps[1], model=model)  # type: ignore[arg-type]
    assert grid_error(h, truth[0], 96, 96) < 0.5


def test_flat_maps_give_identity_and_zero_ratio() -> None:
    flat = np.ones((64, 64), np.uint8)
    h, ratio = bevflow.estimate_homography(flat, flat)
    np.testing.assert_array_equal(h, np.eye(3))
    assert ratio == 0.0


# --- forecasts ----------------------------------------------------------------------------


@pytest.mark.parametrize("model", ["homography", "rigid"])
def test_forecast_warps_the_last_frame_by_powers_of_the_estimate(
    drives: list[tuple[np.ndarray, np.ndarray]], model: str
) -> None:
    frames, _ = drives[0]
    history = frames[:4]
    maps = bevflow.height_map(history)
    h, _ = bevflow.estimate_homography(maps[2], maps[3], model=model)  # type: ignore[arg-type]
    out = bevflow.forecast(history, steps=3, model=model)  # type: ignore[arg-type]
    assert out.shape == (3, 200, 200, 16) and out.dtype == np.uint8
    for k in range(3):
        hk = np.linalg.matrix_power(h, k + 1)
        np.testing.assert_array_equal(out[k], bevflow.warp(history[-1], hk))
        # OpenCV agrees everywhere but at cells within 1e-4 of a rounding tie
        differ = (out[k] != warp_reference(history[-1], hk)).any(axis=-1)
        assert not (differ & ~near_ties(hk, 200, 200)).any()
        assert differ.sum() <= 3


def test_forecast_beats_copying_the_last_frame(
    drives: list[tuple[np.ndarray, np.ndarray]],
) -> None:
    for frames, _ in drives:
        out = bevflow.forecast(frames[:4], steps=2)
        future = frames[4:6]
        occupied = future != FREE
        copy_hits = ((frames[3][None] == future) & occupied).sum()
        forecast_hits = ((out == future) & occupied).sum()
        assert forecast_hits > 1.2 * copy_hits


def test_ego_motion_homographies_and_poses_give_the_same_forecast(
    drives: list[tuple[np.ndarray, np.ndarray]],
) -> None:
    frames, truth = drives[1]
    history, future_h = frames[:4], truth[3:5]  # motions from frame 3 to 4 and 4 to 5
    out = bevflow.forecast(history, steps=2, ego_motion=future_h)
    np.testing.assert_array_equal(out[0], warp_reference(history[-1], future_h[0]))
    np.testing.assert_array_equal(out[1], warp_reference(history[-1], future_h[1] @ future_h[0]))

    rel = np.stack(
        [np.linalg.inv(yaw_pose(2.0, 0.5, 0.05)), np.linalg.inv(yaw_pose(2.0, 0.0, 0.0))]
    )
    as_h = np.stack([homography_from_motion(r, (200, 200), VOXEL) for r in rel])
    np.testing.assert_array_equal(
        bevflow.forecast(history, steps=2, ego_motion=rel),
        bevflow.forecast(history, steps=2, ego_motion=as_h),
    )


@pytest.mark.parametrize("motion", ["last-pair", "instances"])
def test_an_extended_edge_is_opencvs_replicated_border_without_movers(
    drives: list[tuple[np.ndarray, np.ndarray]], motion: str
) -> None:
    frames, truth = drives[1]
    history, future_h = frames[:4], truth[3:5]
    h2 = future_h[1] @ future_h[0]
    free = bevflow.forecast(history, steps=2, ego_motion=future_h, motion=motion)  # type: ignore[arg-type]
    out = bevflow.forecast(history, steps=2, ego_motion=future_h, motion=motion, edge="extend")  # type: ignore[arg-type]
    inside = bevflow.warp(np.zeros((200, 200, 1), np.uint8), h2)[..., 0] != FREE
    assert 0 < (~inside).sum() < inside.sum()  # a band enters the grid
    # the warp's columns as they were; the band OpenCV's replicated border, movers free
    np.testing.assert_array_equal(out[1][inside], free[1][inside])
    replicated = warp_reference(history[-1], h2, cv2.BORDER_REPLICATE)
    movable = np.isin(replicated, MOVABLE_CLASSES)
    want = np.where(movable, FREE, replicated)[~inside]
    differ = (out[1][~inside] != want).any(axis=-1)
    assert not (differ & ~near_ties(h2, 200, 200)[~inside]).any()
    assert (want != FREE).any() and (free[1][~inside] == FREE).all()  # "free" leaves it free


def test_batch_equals_one_by_one_and_threads_do_not_change_it(
    drives: list[tuple[np.ndarray, np.ndarray]],
) -> None:
    batch = np.stack([frames[:4] for frames, _ in drives])
    one_by_one = np.stack([bevflow.forecast(seq) for seq in batch])
    np.testing.assert_array_equal(bevflow.forecast(batch, threads=1), one_by_one)
    np.testing.assert_array_equal(bevflow.forecast(batch, threads=2), one_by_one)
    per_sequence = np.stack([truth[3:5] for _, truth in drives])  # (B, steps, 3, 3)
    shared = bevflow.forecast(batch, steps=2, ego_motion=per_sequence[0])
    separate = bevflow.forecast(batch, steps=2, ego_motion=per_sequence)
    np.testing.assert_array_equal(shared[0], separate[0])
    for seq, motions, out in zip(batch, per_sequence, separate, strict=True):
        np.testing.assert_array_equal(out[0], warp_reference(seq[-1], motions[0]))


_BASELINE_RUN = """
import sys
import numpy as np
from fsfnet import bevflow
data = np.load(sys.argv[1])
np.savez(
    sys.argv[2],
    simd=np.array(bevflow.SIMD),
    forecast=bevflow.forecast(data["history"], steps=3),
    batch=bevflow.forecast(data["batch"], steps=2, threads=2),
    warp=bevflow.warp(data["history"][-1], data["h"]),
    maps=bevflow.height_map(data["history"]),
)
"""


def test_the_baseline_instruction_set_gives_the_same_results(
    drives: list[tuple[np.ndarray, np.ndarray]], tmp_path: Path
) -> None:
    if bevflow.SIMD in ("baseline", "native"):
        pytest.skip(f"this process runs {bevflow.SIMD!r} code already: nothing to compare")
    history = drives[0][0][:4]
    batch = np.stack([frames[:4] for frames, _ in drives[:2]])
    h = np.array([[0.99, -0.12, 4.3], [0.11, 1.01, -2.7], [2e-4, -1e-4, 1.0]])
    np.savez(tmp_path / "input.npz", history=history, batch=batch, h=h)
    env = {**os.environ, "FSFNET_SIMD": "baseline"}
    subprocess.run(
        [sys.executable, "-c", _BASELINE_RUN, str(tmp_path / "input.npz"), str(tmp_path / "out")],
        env=env,
        check=True,
    )
    baseline = np.load(tmp_path / "out.npz")
    assert str(baseline["simd"]) == "baseline"
    np.testing.assert_array_equal(baseline["forecast"], bevflow.forecast(history, steps=3))
    np.testing.assert_array_equal(baseline["batch"], bevflow.forecast(batch, steps=2))
    np.testing.assert_array_equal(baseline["warp"], bevflow.warp(history[-1], h))
    np.testing.assert_array_equal(baseline["maps"], bevflow.height_map(history))


def test_an_unknown_simd_cap_is_named_and_ignored() -> None:
    code = "from fsfnet import bevflow; print(bevflow.SIMD)"
    env = {**os.environ, "FSFNET_SIMD": "sse9"}
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    assert "FSFNET_SIMD='sse9'" in done.stderr
    if "FSFNET_SIMD" not in os.environ:  # this process is not capped either
        assert done.stdout.strip() == bevflow.SIMD


def test_constant_velocity_survives_one_bad_pair(
    drives: list[tuple[np.ndarray, np.ndarray]],
) -> None:
    frames, _ = drives[2]
    history = frames[:4].copy()
    history[2] = FREE  # a lost frame: the last pair has nothing to match
    future = frames[4]
    occupied = future != FREE
    last_pair = bevflow.forecast(history, steps=1)[0]
    constant = bevflow.forecast(history, steps=1, motion="constant-velocity")[0]
    assert ((constant == future) & occupied).sum() > 1.2 * ((last_pair == future) & occupied).sum()


# --- bad input ----------------------------------------------------------------------------

VOL = np.full((8, 8, 4), FREE, np.uint8)
HISTORY = np.full((3, 8, 8, 4), FREE, np.uint8)
POINTS = np.arange(12, dtype=np.float64).reshape(6, 2)


@pytest.mark.parametrize(
    ("call", "argument"),
    [
        (lambda: bevflow.height_map(VOL[0]), "vol"),  # wrong ndim
        (lambda: bevflow.height_map(VOL.astype(np.int64)), "vol"),  # wrong dtype
        (lambda: bevflow.height_map(np.full((2, 2, 2), 18, np.uint8)), "vol"),  # label > 17
        (lambda: bevflow.height_map(np.zeros((2, 0, 3), np.uint8)), "vol"),  # empty
        (lambda: bevflow.warp(VOL, np.eye(2)), "H"),  # wrong size
        (lambda: bevflow.warp(VOL, np.full((3, 3), np.nan)), "H"),  # NaN
        (lambda: bevflow.warp(VOL, np.zeros((3, 3))), "H"),  # singular
        (lambda: bevflow.flow(np.where(np.eye(3) > 0, np.inf, 0.0), (4, 4)), "H"),  # inf
        (lambda: bevflow.flow(np.zeros((3, 3)), (4, 4)), "H"),  # singular, as for warp
        (lambda: bevflow.flow(np.eye(3), (4,)), "shape"),
        (lambda: bevflow.find_homography(POINTS[:3], POINTS[:3]), "src_pts"),  # < 4 points
        (lambda: bevflow.find_homography(POINTS, POINTS[:5]), "dst_pts"),  # mismatched
        (lambda: bevflow.find_homography(POINTS.ravel(), POINTS.ravel()), "src_pts"),
        (lambda: bevflow.find_homography(POINTS, np.where(POINTS > 5, np.inf, POINTS)), "dst_pts"),
        (lambda: bevflow.find_homography(POINTS, POINTS, ransac_threshold=0), "ransac_threshold"),
        (lambda: bevflow.estimate_homography(VOL[..., 0], VOL[:4, :, 0]), "h1"),
        (lambda: bevflow.estimate_homography(VOL, VOL), "h0"),
        (lambda: bevflow.forecast(HISTORY[:1]), "history"),  # fewer than two frames
        (lambda: bevflow.forecast(HISTORY[0]), "history"),  # wrong ndim
        (lambda: bevflow.forecast(HISTORY.astype(np.float32)), "history"),
        (lambda: bevflow.forecast(np.full((2, 8, 8, 4), 30, np.uint8)), "history"),
        (lambda: bevflow.forecast(HISTORY, steps=0), "steps"),
        (lambda: bevflow.forecast(HISTORY, steps=-2), "steps"),
        (lambda: bevflow.forecast(HISTORY, motion="magic"), "motion"),  # type: ignore[arg-type]
        (lambda: bevflow.forecast(HISTORY, model="affine"), "model"),  # type: ignore[arg-type]
        (lambda: bevflow.forecast(HISTORY, edge="wrap"), "edge"),  # type: ignore[arg-type]
        (lambda: bevflow.warp(VOL, np.eye(3), edge="wrap"), "edge"),  # type: ignore[arg-type]
        (lambda: bevflow.forecast(HISTORY, steps=2, ego_motion=np.eye(3)[None]), "ego_motion"),
        (
            lambda: bevflow.forecast(HISTORY, steps=1, ego_motion=np.eye(3)[None] * np.nan),
            "ego_motion",
        ),
        (lambda: bevflow.forecast(HISTORY, steps=1, ego_motion=np.zeros((1, 3, 3))), "ego_motion"),
        (lambda: bevflow.forecast(HISTORY, threads=0), "threads"),
        (lambda: bevflow.forecast(HISTORY, threads=100_000), "threads"),
        (lambda: bevflow.forecast(np.stack([HISTORY] * 2), threads=100_000), "threads"),
        (lambda: bevflow.forecast(HISTORY, motion=None), "motion"),  # type: ignore[arg-type]
        (lambda: bevflow.forecast(HISTORY, model=None), "model"),  # type: ignore[arg-type]
    ],
)
def test_bad_input_raises_a_named_input_error(call, argument: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(InputError, match=rf"^{argument}: expected"):
        call()


def test_a_bad_sequence_of_a_batch_is_named() -> None:
    batch = np.stack([HISTORY] * 4)
    batch[1, 0, 0, 0, 0] = 18
    batch[3, 1, 2, 2, 1] = 40
    for threads in (1, 2):
        with pytest.raises(InputError, match=r"^history: sequence 1: expected labels"):
            bevflow.forecast(batch, threads=threads)


def test_memory_no_input_can_have_is_an_error_not_an_abort() -> None:
    with pytest.raises(InputError, match="more memory than can be allocated"):
        bevflow.flow(np.eye(3), (10**6, 10**6))
    huge = np.broadcast_to(VOL[:1, :1, :1], (10**5, 10**4, 10**4, VOL.shape[2]))  # no memory
    for call in (bevflow.height_map, lambda v: bevflow.warp(v, np.eye(3))):
        with pytest.raises(MemoryError, match="not enough memory"):
            call(huge)
    history = np.broadcast_to(HISTORY[:, :1, :1], (2, 3, 10**5, 10**5, HISTORY.shape[3]))
    with pytest.raises(MemoryError):
        bevflow.forecast(history)


def test_thread_counts_share_one_pool() -> None:
    def os_threads() -> int:
        status = Path("/proc/self/status").read_text()
        return int(status.split("Threads:")[1].split()[0])

    if not Path("/proc/self/status").exists():
        pytest.skip("counts OS threads through /proc")
    batch = np.stack([HISTORY] * 3)
    bevflow.forecast(batch, threads=2)
    before = os_threads()
    for _ in range(10):
        for threads in (2, 3, 4):  # at most 4 per core: allowed on any machine
            bevflow.forecast(batch, threads=threads)
    # one pool lives at a time (a replaced pool's threads end a moment later): at most the
    # largest count more once they have, where keeping every pool would add 90
    deadline = time.monotonic() + 10
    while os_threads() - before > 4 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert os_threads() - before <= 4


def test_input_error_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="steps"):
        bevflow.forecast(HISTORY, steps=0)


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


DEVICES = ["cpu"] + (["cuda"] if importlib.util.find_spec("torch") and _cuda() else [])


@pytest.mark.parametrize("device", DEVICES)
def test_torch_tensors_are_accepted(device: str) -> None:
    import torch

    h = np.array([[1.0, 0.1, 2.0], [0.0, 1.0, -1.0], [0.0, 0.0, 1.0]])
    # requires_grad: np.asarray alone raises on it; a CUDA tensor it cannot read at all
    h_t = torch.tensor(h, device=device, requires_grad=True)
    np.testing.assert_array_equal(bevflow.flow(h_t, (6, 5)), bevflow.flow(h, (6, 5)))
    history = np.random.default_rng(4).integers(0, FREE + 1, (3, 16, 16, 4)).astype(np.uint8)
    vol_t = torch.from_numpy(history[0]).to(device)
    np.testing.assert_array_equal(bevflow.warp(vol_t, h_t), bevflow.warp(history[0], h))
    np.testing.assert_array_equal(bevflow.height_map(vol_t), bevflow.height_map(history[0]))
    history_t = torch.from_numpy(history).to(device)
    np.testing.assert_array_equal(bevflow.forecast(history_t), bevflow.forecast(history))
