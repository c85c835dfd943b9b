"""BEV-flow engine vs the OpenCV + NumPy pipeline a user would write instead.

Both forecast 4 future frames from the last two of 4 history frames, on the same synthetic
drives with known ego motion (flat ground, static boxes of varied heights, moving cars):

- engine: ``fsfnet.bevflow.forecast(history, threads=1)``, and with per-object motion
  (``motion="instances"``), whose cost is printed as a ratio to the plain forecast;
- OpenCV: NumPy height maps, ORB on the height maps (scaled to 0..255), brute-force Hamming
  matching with cross-check, ``cv2.findHomography(..., cv2.RANSAC, 3.0)``, then
  ``cv2.warpPerspective`` (nearest, border 17) of the last frame by ``H^k``, 4 slices a call.

Printed, per scene set: ms per 4-step forecast (one thread; the median over drives of the
fastest of ``--repeats`` interleaved runs, the least disturbed by other load) for the
engine's two models (``model="homography"``, the paper's default, and ``model="rigid"``) and
for OpenCV, the ratios, the instructions per forecast of each (valgrind's cachegrind, when
installed: the repeatable measure on a shared, loaded machine, where wall-clock ratios swing
by 30 % and more), and the homography error of each (mean distance over the grid to the true
motion, in cells); then the engine's batch throughput on 1 and 2 threads.

    python benchmarks/bench_bevflow.py [--sequences 12] [--synth 4] [--repeats 5]
        [--no-instructions]
    FSFNET_SIMD=baseline python benchmarks/bench_bevflow.py   # the SSE2 code paths only

The drives are a box world (``fsfnet.testing.TRAFFIC``, the generator the tests use too) and,
when ``--synth`` > 0, scenes of the project's synthetic town (``fsfnet.data.synth``: hills,
rough ground, noise, traffic).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial

import cv2
import numpy as np

from fsfnet import bevflow, testing
from fsfnet.geometry import homography_from_motion

FREE = 17
VOXEL = 0.4
SHAPE = (200, 200, 16)


# --- synthetic drives --------------------------------------------------------------------


def drive(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """4 frames `(T, X, Y, Z)` of the traffic box world and the `(T - 1, 3, 3)` true grid
    homographies between them."""
    return testing.drive(rng, 4, SHAPE, testing.TRAFFIC)


# --- the OpenCV pipeline ------------------------------------------------------------------

_ORB = cv2.ORB_create(nfeatures=500)
_MATCHER = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)


def numpy_height_map(vol: np.ndarray) -> np.ndarray:
    occupied = vol != FREE
    top = vol.shape[-1] - np.argmax(occupied[..., ::-1], axis=-1)
    return np.where(occupied.any(axis=-1), top, 0).astype(np.uint8)


def opencv_homography(vol0: np.ndarray, vol1: np.ndarray) -> np.ndarray:
    scale = 255 // vol0.shape[-1]
    h0, h1 = numpy_height_map(vol0) * scale, numpy_height_map(vol1) * scale
    k0, d0 = _ORB.detectAndCompute(h0, None)
    k1, d1 = _ORB.detectAndCompute(h1, None)
    if d0 is None or d1 is None:
        return np.eye(3)
    matches = _MATCHER.match(d0, d1)
    if len(matches) < 4:
        return np.eye(3)
    src = np.float32([k0[m.queryIdx].pt for m in matches])
    dst = np.float32([k1[m.trainIdx].pt for m in matches])
    h, _ = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
    return np.eye(3) if h is None else h


def opencv_forecast(history: np.ndarray, steps: int = 4) -> np.ndarray:
    h = opencv_homography(history[-2], history[-1])
    last = history[-1]
    rows, cols, levels = last.shape
    out = np.empty((steps, *last.shape), np.uint8)
    for k in range(steps):
        hk = np.linalg.matrix_power(h, k + 1)
        for g in range(0, levels, 4):
            out[k, :, :, g : g + 4] = cv2.warpPerspective(
                np.ascontiguousarray(last[:, :, g : g + 4]),
                hk,
                (cols, rows),
                flags=cv2.INTER_NEAREST,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=(FREE,) * 4,
            ).reshape(rows, cols, -1)
    return out


# --- measures -----------------------------------------------------------------------------


def grid_error(a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance, in cells, between the images of every grid cell under a and b."""
    v, u = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]]
    p = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    pa, pb = a @ p, b @ p
    return float(np.linalg.norm(pa[:2] / pa[2] - pb[:2] / pb[2], axis=0).mean())


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def summary(errors: list[float]) -> str:
    e = np.asarray(errors)
    return f"mean {e.mean():6.3f}  median {np.median(e):6.3f}  max {e.max():7.3f}"


def synth_drives(count: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Scenes of the synthetic world (`fsfnet.data.synth`) and their true homographies."""
    from fsfnet.data.synth import SynthConfig, make_scene

    out = []
    for i in range(count):
        scene = make_scene(np.random.default_rng(seed + i), 4, SynthConfig(grid=SHAPE))
        e = scene.poses
        rel = np.linalg.inv(e[1:]) @ e[:-1]
        truth = np.stack([homography_from_motion(r, SHAPE, VOXEL) for r in rel])
        out.append((scene.semantics, truth))
    return out


MODELS = ("homography", "rigid")


def run_pipeline(pipeline: str, history: np.ndarray) -> object:
    """One 4-step forecast by `pipeline`: "opencv", an engine model, or "instances" (the
    engine's default model with per-object motion)."""
    if pipeline == "opencv":
        return opencv_forecast(history)
    if pipeline == "instances":
        return bevflow.forecast(history, threads=1, motion="instances")
    return bevflow.forecast(history, threads=1, model=pipeline)  # type: ignore[arg-type]


def instructions(pipeline: str, histories: np.ndarray, extra: int = 3) -> float | None:
    """Instructions per forecast of `pipeline`, by cachegrind: the difference of a run with
    1 + `extra` forecasts and one with 1 (start-up and first-call costs cancel); None
    without valgrind."""
    valgrind = shutil.which("valgrind")
    if valgrind is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "histories.npy")
        np.save(path, histories)
        counts = []
        for n in (1, 1 + extra):
            command = [
                valgrind, "--tool=cachegrind", "--cache-sim=no",
                "--cachegrind-out-file=/dev/null", sys.executable, __file__,
                "--count", pipeline, path, str(n),
            ]  # fmt: skip
            env = {**os.environ, "RAYON_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
            done = subprocess.run(command, capture_output=True, text=True, env=env, check=True)
            found = re.search(r"I\s+refs:\s+([\d,]+)", done.stderr)
            if found is None:
                return None
            counts.append(int(found.group(1).replace(",", "")))
    return (counts[1] - counts[0]) / extra


def count_main(pipeline: str, path: str, n: int) -> None:
    """The child of :func:`instructions`: `n` forecasts of the saved histories, cycling."""
    cv2.setNumThreads(1)
    histories = np.load(path)
    for i in range(n):
        run_pipeline(pipeline, histories[i % len(histories)])


def compare(
    name: str, drives: list[tuple[np.ndarray, np.ndarray]], repeats: int, count: bool
) -> None:
    """Times the pipelines (interleaved, one thread each) and prints their errors."""
    pipelines = (*MODELS, "instances", "opencv")
    ms: dict[str, list[float]] = {p: [] for p in pipelines}
    errors: dict[str, list[float]] = {p: [] for p in (*MODELS, "opencv")}
    for frames, truth in drives:
        history = frames[:4]
        for p in pipelines:  # warm-up
            run_pipeline(p, history)
        runs: dict[str, list[float]] = {p: [] for p in pipelines}
        for _ in range(repeats):  # interleaved, so all see the same machine load
            for p in pipelines:
                runs[p].append(median_ms(partial(run_pipeline, p, history), 1))
        for p in pipelines:  # the fastest run of each drive: the least disturbed by load
            ms[p].append(min(runs[p]))
        maps = bevflow.height_map(history[-2:])
        for model in MODELS:
            h, _ = bevflow.estimate_homography(maps[0], maps[1], model=model)  # type: ignore[arg-type]
            errors[model].append(grid_error(h, truth[2]))
        errors["opencv"].append(grid_error(opencv_homography(history[-2], history[-1]), truth[2]))

    histories = np.stack([frames[:4] for frames, _ in drives[:4]])
    counts = {p: instructions(p, histories) if count else None for p in pipelines}
    median = {p: float(np.median(v)) for p, v in ms.items()}
    print(f"{name}: {len(drives)} drives, 4 history frames of {SHAPE}, 4-step forecast")
    print(f"  {'pipeline':<20} {'ms':>7} {'x faster':>9} {'Minstr':>8} {'x fewer':>8}")
    for p in pipelines:
        label = "opencv" if p == "opencv" else f"engine, {p}"
        speed = median["opencv"] / median[p]
        c, base = counts[p], counts["opencv"]
        c_text = f"{c / 1e6:8.1f}" if c else f"{'-':>8}"
        ratio = f"{base / c:8.1f}" if c and base else f"{'-':>8}"
        print(f"  {label:<20} {median[p]:7.2f} {speed:9.1f} {c_text} {ratio}")
    print(
        "  per-object motion (motion='instances') costs "
        f"{median['instances'] / median['homography']:.2f}x the plain forecast"
    )
    print("  homography error vs the true ego motion (mean over the grid, cells):")
    for p in (*MODELS, "opencv"):
        label = "opencv" if p == "opencv" else f"engine, {p}"
        print(f"    {label:<20} {summary(errors[p])}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=12, help="box-world drives")
    parser.add_argument("--synth", type=int, default=4, help="fsfnet.data.synth scenes (0: none)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--no-instructions", action="store_true", help="skip the valgrind instruction counts"
    )
    parser.add_argument("--count", nargs=3, help=argparse.SUPPRESS)  # the counting child
    args = parser.parse_args()
    if args.count:
        count_main(args.count[0], args.count[1], int(args.count[2]))
        return

    cv2.setNumThreads(1)
    count = not args.no_instructions
    print(
        "Wall-clock times are medians on a machine possibly shared and loaded; the"
        " instruction counts\n(valgrind cachegrind, one thread) are the repeatable measure."
    )
    print(
        f"Engine vector instructions: {bevflow.SIMD} (cap them with"
        " FSFNET_SIMD=baseline|avx2|avx512;\nvalgrind runs hide AVX-512, so instruction counts"
        " are of avx2 at most).\n"
    )
    rng = np.random.default_rng(args.seed)
    drives = [drive(rng) for _ in range(args.sequences)]
    compare("box world", drives, args.repeats, count)
    if args.synth > 0:
        compare("synthetic town", synth_drives(args.synth, args.seed), args.repeats, count)

    histories = np.stack([frames[:4] for frames, _ in drives])  # (B, 4, X, Y, Z)
    print(f"batch throughput ({len(histories)} box-world drives in one call):")
    base = None
    for threads in (1, 2):
        bevflow.forecast(histories, threads=threads)
        ms = median_ms(partial(bevflow.forecast, histories, threads=threads), args.repeats)
        rate = 1e3 * len(histories) / ms
        base = base or rate
        print(f"  {threads} thread(s): {rate:7.1f} sequences/s  ({rate / base:.2f}x)")
    print(
        f"  (scaling needs {os.cpu_count()} cores free; on a machine loaded by other work,"
        " as this one may be, the 2-thread figure is unreliable)"
    )


if __name__ == "__main__":
    main()
