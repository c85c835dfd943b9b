"""Pictures: BEV panels of history, ground truth and forecasts, trajectories, 3D voxels.

Matplotlib with the Agg backend (no display needed), the paper's palette
(:data:`fsfnet.labels.PALETTE`), free space not drawn. BEV panels show each column's
top-most non-free label with the ego frame's x axis (forward) pointing up and y (left)
pointing left, as seen from above.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib import patheffects
from matplotlib.axes import Axes
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from fsfnet.errors import InputError
from fsfnet.geometry import relative_motion
from fsfnet.labels import CLASS_NAMES, FREE, PALETTE, VOXEL_SIZE
from fsfnet.metrics import bev_labels
from fsfnet.planning_metrics import EGO_LENGTH_M, EGO_WIDTH_M

BACKGROUND = (1.0, 1.0, 1.0)
PRED_COLOR = "#ffffff"  # drawn with a black outline: readable on every class colour
TRUE_COLOR = "#111111"


def palette_rgb() -> np.ndarray:
    """``(18, 3)`` float colours, index = label; free is the background."""
    colors = np.array([PALETTE[i] for i in range(FREE + 1)], dtype=np.float64) / 255.0
    colors[FREE] = BACKGROUND
    return colors


def bev_image(volume: np.ndarray) -> np.ndarray:
    """RGB picture ``(X, Y, 3)`` of a frame ``(X, Y, Z)``, already turned for display."""
    volume = _checked_frames(volume, "a frame", 3)
    labels = bev_labels(volume)
    return palette_rgb()[labels][::-1, ::-1]  # rows: x decreasing; columns: y decreasing


def _checked_frames(frames: Any, name: str, ndim: int = 4) -> np.ndarray:
    """``frames`` as an array of ``ndim`` axes of labels 0..17, else an :class:`InputError`
    (checked before a figure is opened, so that a bad input leaves none behind)."""
    frames = np.asarray(frames)
    if frames.ndim != ndim or frames.size == 0 or not 0 <= frames.min() <= frames.max() <= FREE:
        axes = "(X, Y, Z)" if ndim == 3 else "(T, X, Y, Z)"
        raise InputError(f"{name} must be {axes} labels 0..{FREE}, got shape {frames.shape}")
    return frames


def _extent(shape: tuple[int, ...], voxel_size: float) -> tuple[float, float, float, float]:
    half_x, half_y = shape[0] * voxel_size / 2, shape[1] * voxel_size / 2
    return (half_y, -half_y, -half_x, half_x)  # left, right, bottom, top in metres


def draw_bev(
    ax: Axes,
    volume: np.ndarray,
    voxel_size: float = VOXEL_SIZE,
    trajs: Mapping[str, np.ndarray] | None = None,
    title: str = "",
    start: tuple[float, float] = (0.0, 0.0),
) -> None:
    """One BEV panel on ``ax``; ``trajs`` maps a legend label to an ``(F, 2)`` trajectory,
    each drawn from ``start`` (where the ego stood when it was planned)."""
    extent = _extent(volume.shape, voxel_size)
    ax.imshow(bev_image(volume), extent=extent, interpolation="nearest")
    ax.add_patch(
        Rectangle(
            (-EGO_WIDTH_M / 2, -EGO_LENGTH_M / 2 + 0.5),
            EGO_WIDTH_M,
            EGO_LENGTH_M,
            facecolor="none",
            edgecolor="black",
            linewidth=1.0,
        )
    )
    for index, (label, traj) in enumerate((trajs or {}).items()):
        points = np.vstack([start, np.asarray(traj, dtype=np.float64)])
        color = TRUE_COLOR if index == 0 else PRED_COLOR
        style = "-" if index == 0 else "--"
        outline = [patheffects.withStroke(linewidth=3.2, foreground="black")] if index else []
        ax.plot(
            points[:, 1],
            points[:, 0],
            style,
            color=color,
            lw=1.6,
            label=label,
            path_effects=outline,
        )
        ax.plot(points[1:, 1], points[1:, 0], "o", color=color, ms=2.5, mec="black", mew=0.6)
    # trajectories leaving the grid must not resize the panel
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])


def class_legend(volumes: Sequence[np.ndarray]) -> list[Patch]:
    """Legend patches for the classes present in ``volumes``."""
    present: set[int] = set()
    for volume in volumes:
        present.update(int(v) for v in np.unique(volume))
    colors = palette_rgb()
    return [
        Patch(facecolor=colors[c], edgecolor="0.4", label=CLASS_NAMES[c])
        for c in sorted(present)
        if c != FREE
    ]


def draw_forecast(
    history: np.ndarray,
    future: np.ndarray,
    predictions: Mapping[str, np.ndarray],
    path: str | Path,
    *,
    true_traj: np.ndarray | None = None,
    pred_trajs: Mapping[str, np.ndarray] | None = None,
    voxel_size: float = VOXEL_SIZE,
    title: str = "",
    zoom_m: float = 12.0,
    ego_poses: np.ndarray | None = None,
) -> Path:
    """History | ground-truth future | each method's forecast, one row each, in BEV.

    ``history (H, X, Y, Z)``, ``future (F, X, Y, Z)``, ``predictions`` method -> ``(F, ...)``;
    trajectories ``(F, 2)`` in metres in the ego frame of the last history frame. Each
    future panel is a frame in its own ego coordinates: with ``ego_poses (H + F, 4, 4)`` the
    trajectories are drawn in that panel's frame (the ego box then sits on the true
    trajectory's point of that step), else as given. With a true trajectory, a last column
    repeats the last frame zoomed to ``zoom_m`` metres around the ego so the trajectories
    read. Writes a PNG and returns its path.
    """
    history, future = _checked_frames(history, "history"), _checked_frames(future, "future")
    predictions = {n: _checked_frames(v, f"predictions[{n!r}]") for n, v in predictions.items()}
    rows = [("History", list(history), [f"t{k - len(history) + 1}" for k in range(len(history))])]
    rows.append(("Ground truth", list(future), [f"Next-{k + 1}" for k in range(len(future))]))
    rows += [
        (name, list(labels), [f"Next-{k + 1}" for k in range(len(labels))])
        for name, labels in predictions.items()
    ]
    frames_cols = max(len(frames) for _, frames, _ in rows)
    zoom = true_traj is not None and zoom_m > 0
    cols = frames_cols + int(zoom)
    size = 2.6
    fig, axes = plt.subplots(
        len(rows), cols, figsize=(size * cols + 1.9, size * len(rows) + 0.5), squeeze=False
    )
    for r, (name, frames, titles) in enumerate(rows):
        for c in range(cols):
            ax = axes[r, c]
            last = c == frames_cols  # the zoomed copy of the last frame
            if (c >= len(frames) and not last) or (last and r == 0):
                ax.axis("off")
                continue
            k = len(frames) - 1 if last else c
            trajs: dict[str, np.ndarray] = {}
            if r > 0 and true_traj is not None:
                trajs["true"] = np.asarray(true_traj)[: k + 1]
            if r > 1 and pred_trajs and name in pred_trajs:
                trajs["predicted"] = np.asarray(pred_trajs[name])[: k + 1]
            start = (0.0, 0.0)
            if ego_poses is not None and r > 0:  # into the panel's frame, future frame k
                frame = (len(history) - 1, len(history) + k)
                trajs = {n: _in_frame(t, ego_poses, *frame) for n, t in trajs.items()}
                x0, y0 = _in_frame(np.zeros((1, 2)), ego_poses, *frame)[0]
                start = (float(x0), float(y0))
            label = f"{titles[k]}, ±{zoom_m:g} m" if last else titles[k]
            draw_bev(ax, frames[k], voxel_size, trajs, label, start)
            if last:
                ax.set_xlim(zoom_m, -zoom_m)
                ax.set_ylim(-zoom_m, zoom_m)
            if c == 0:
                ax.set_ylabel(name, fontsize=10)
    handles: list[Any] = class_legend([history, future, *predictions.values()])
    if true_traj is not None:
        handles.append(Line2D([], [], color=TRUE_COLOR, lw=1.6, label="true trajectory"))
    if pred_trajs and any(name in pred_trajs for name in predictions):
        handles.append(
            Line2D(
                [],
                [],
                color=PRED_COLOR,
                ls="--",
                lw=1.6,
                label="predicted trajectory",
                path_effects=[patheffects.withStroke(linewidth=3.2, foreground="black")],
            )
        )
    fig.legend(
        handles=handles,
        loc="center right",
        fontsize=8,
        frameon=False,
    )
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1 - 1.8 / (size * cols + 1.9), 1))
    return _save(fig, path)


def _in_frame(traj: np.ndarray, poses: np.ndarray, reference: int, target: int) -> np.ndarray:
    """``traj (n, 2)`` from the ego coordinates of frame ``reference`` into those of frame
    ``target``, with ``poses (T, 4, 4)`` ego-to-global."""
    poses = np.asarray(poses, dtype=np.float64)
    motion = relative_motion(poses[reference], poses[target])
    points = np.asarray(traj, dtype=np.float64)
    return points @ motion[:2, :2].T + motion[:2, 3]


# Unit-cube faces: (neighbour offset, four corner offsets, shade); the bottom is never seen.
_FACES: tuple[tuple[tuple[int, int, int], list[tuple[int, int, int]], float], ...] = (
    ((0, 0, 1), [(0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)], 1.0),
    ((1, 0, 0), [(1, 0, 0), (1, 1, 0), (1, 1, 1), (1, 0, 1)], 0.8),
    ((-1, 0, 0), [(0, 0, 0), (0, 1, 0), (0, 1, 1), (0, 0, 1)], 0.8),
    ((0, 1, 0), [(0, 1, 0), (1, 1, 0), (1, 1, 1), (0, 1, 1)], 0.65),
    ((0, -1, 0), [(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)], 0.65),
)


# Where FSF-Net's label of a column comes from, as colours of draw_sources.
SOURCES: tuple[tuple[str, tuple[float, float, float]], ...] = (
    ("free in all three", BACKGROUND),
    ("both inputs agree", (0.75, 0.75, 0.75)),
    ("from BEV flow", (0.12, 0.47, 0.71)),
    ("from VQ-Mamba", (1.0, 0.5, 0.05)),
    ("the fusion's own", (0.58, 0.40, 0.74)),
)


def source_map(bev: np.ndarray, vq: np.ndarray, fused: np.ndarray) -> np.ndarray:
    """Per column of frames ``(X, Y, Z)``: the index into :data:`SOURCES` of where the fused
    top label comes from (the two inputs' top labels compared with it), int ``(X, Y)``."""
    top = [bev_labels(_checked_frames(v, "a frame", 3)) for v in (bev, vq, fused)]
    b, v, f = top
    out = np.full(f.shape, 4, dtype=np.int64)
    out[(f == b) & (b != v)] = 2
    out[(f == v) & (b != v)] = 3
    out[(f == b) & (b == v)] = 1
    out[(f == FREE) & (b == FREE) & (v == FREE)] = 0
    return out


def draw_sources(
    bev: np.ndarray,
    vq: np.ndarray,
    fused: np.ndarray,
    truth: np.ndarray,
    path: str | Path,
    voxel_size: float = VOXEL_SIZE,
    title: str = "",
) -> Path:
    """Where FSF-Net took each column's label from (BEV flow, VQ-Mamba, both, or its own
    U-Net correction) at every future frame, and below where that label is right or wrong
    against ``truth``; all ``(F, X, Y, Z)``. Writes a PNG and returns its path."""
    frames = [_checked_frames(v, n) for v, n in ((bev, "bev"), (vq, "vq"), (fused, "fused"))]
    truth = _checked_frames(truth, "truth")
    steps = truth.shape[0]
    colors = np.array([c for _, c in SOURCES])
    fig, axes = plt.subplots(2, steps, figsize=(2.6 * steps, 7.0), squeeze=False)
    extent = _extent(truth.shape[1:], voxel_size)
    for k in range(steps):
        sources = source_map(frames[0][k], frames[1][k], frames[2][k])
        axes[0, k].imshow(colors[sources][::-1, ::-1], extent=extent, interpolation="nearest")
        axes[0, k].set_title(f"source, Next-{k + 1}", fontsize=9)
        fused_top, true_top = bev_labels(frames[2][k]), bev_labels(truth[k])
        judged = np.full((*fused_top.shape, 3), BACKGROUND)
        seen = (fused_top != FREE) | (true_top != FREE)
        judged[seen & (fused_top == true_top)] = (0.30, 0.69, 0.29)
        judged[seen & (fused_top != true_top)] = (0.89, 0.10, 0.11)
        axes[1, k].imshow(judged[::-1, ::-1], extent=extent, interpolation="nearest")
        axes[1, k].set_title(f"FSF-Net right or wrong, Next-{k + 1}", fontsize=8)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    handles = [Patch(facecolor=c, edgecolor="black", label=n) for n, c in SOURCES]
    handles += [
        Patch(facecolor=(0.30, 0.69, 0.29), label="right (top label)"),
        Patch(facecolor=(0.89, 0.10, 0.11), label="wrong"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(title or "Where each source was used", fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 1, 0.96))
    return _save(fig, path)


def voxel_faces(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exposed faces of the non-free voxels of ``(X, Y, Z)``: quads ``(N, 4, 3)`` (voxel
    units) and their shaded RGB colours ``(N, 3)``. Faces between two filled voxels and
    bottoms are dropped, so a whole frame is a few thousand polygons."""
    filled = labels != FREE
    padded = np.pad(filled, 1)
    colors = palette_rgb()
    quads, shades = [], []
    for (dx, dy, dz), corners, shade in _FACES:
        x, y, z = filled.shape
        neighbour = padded[1 + dx : 1 + dx + x, 1 + dy : 1 + dy + y, 1 + dz : 1 + dz + z]
        index = np.argwhere(filled & ~neighbour)  # (N, 3)
        quads.append(index[:, None, :] + np.array(corners)[None])
        shades.append(colors[labels[tuple(index.T)]] * shade)
    return np.concatenate(quads).astype(np.float64), np.concatenate(shades)


def draw_voxels(
    volumes: Mapping[str, np.ndarray],
    path: str | Path,
    *,
    crop: int | None = 120,
    voxel_size: float = VOXEL_SIZE,
    height_scale: float = 2.0,
) -> Path:
    """3D voxel views, one panel per named frame ``(X, Y, Z)``, centre-cropped to ``crop``
    cells; heights are exaggerated ``height_scale`` times so thin ground layers read."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    volumes = {n: _checked_frames(v, f"volumes[{n!r}]", 3) for n, v in volumes.items()}
    count = len(volumes)
    fig = plt.figure(figsize=(4.8 * count, 4.6))
    for index, (name, volume) in enumerate(volumes.items()):
        volume = np.asarray(volume)
        if crop is not None:
            cx, cy = volume.shape[0] // 2, volume.shape[1] // 2
            h = crop // 2
            volume = volume[max(cx - h, 0) : cx + h, max(cy - h, 0) : cy + h]
        quads, colors = voxel_faces(volume)
        ax = fig.add_subplot(1, count, index + 1, projection="3d")
        ax.add_collection3d(
            Poly3DCollection(quads, facecolors=colors, edgecolors=colors * 0.7, linewidths=0.1)
        )
        x, y, z = volume.shape
        ax.set_xlim(0, x)
        ax.set_ylim(0, y)
        ax.set_zlim(0, z)
        ax.set_box_aspect((x, y, z * height_scale), zoom=1.15)
        ax.view_init(elev=38, azim=-150)  # from behind-left of the ego, x (forward) away
        ax.set_axis_off()
        ax.set_title(name, fontsize=10)
    fig.legend(
        handles=class_legend(list(volumes.values())),
        loc="lower center",
        ncol=6,
        fontsize=7,
        frameon=False,
    )
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    return _save(fig, path)


def draw_examples(
    examples: Any,
    out_dir: str | Path,
    voxel_size: float = VOXEL_SIZE,
    voxels: int = 1,
    bev_input: str | None = None,
) -> list[Path]:
    """Pictures of evaluation examples (:class:`fsfnet.evaluate.runner.Example`), given as
    a sequence or as the :class:`~fsfnet.evaluate.runner.Results` that kept them.

    One BEV figure per example, where FSF-Net took each label from (``_sources.png``, when
    the example has BEV-Flow, VQ-Mamba and FSF-Net) and a 3D view (ground truth and each
    forecast at Next-1) for the first ``voxels`` examples, named ``{scene}_t{start}_bev.png``
    / ``_sources.png`` / ``_3d.png`` (by
    position, ``sample_{i}``, when a sample does not say where it comes from). Returns the
    written paths. ``bev_input`` names the BEV-flow row FSF-Net read, for the sources map
    (None: ``bevflow-poses`` where it was scored, else ``bevflow``).
    """
    from fsfnet.evaluate.methods import display_name

    examples = getattr(examples, "examples", examples)
    out = Path(out_dir)
    paths = []
    for i, example in enumerate(examples):
        sample = example.sample
        # named by the window, so that pictures of other windows never overwrite these
        if "scene" in sample and "start" in sample:
            name = f"{sample['scene']}_t{int(sample['start']):03d}"
        else:
            name = f"sample_{i:03d}"
        title = f"{sample.get('scene', '')} start {sample.get('start', '')}".strip()
        labels = {display_name(k): v for k, v in example.labels.items()}
        trajs = {display_name(k): v for k, v in example.trajs.items() if k in example.labels}
        paths.append(
            draw_forecast(
                sample["history"],
                sample["future"],
                labels,
                out / f"{name}_bev.png",
                true_traj=sample.get("future_traj"),
                pred_trajs=trajs,
                voxel_size=voxel_size,
                title=title,
                ego_poses=sample.get("ego_poses"),
            )
        )
        bev_row = bev_input
        if bev_row is None:  # a model with data.past_poses reads the past-pose flow
            bev_row = "bevflow-poses" if "bevflow-poses" in example.labels else "bevflow"
        sources = (bev_row, "vq-mamba", "fsfnet")
        if all(k in example.labels for k in sources):
            bev, vq, fused = (example.labels[k] for k in sources)
            path = out / f"{name}_sources.png"
            paths.append(draw_sources(bev, vq, fused, sample["future"], path, voxel_size, title))
        if i < voxels:
            frames = {"Ground truth Next-1": sample["future"][0]}
            frames.update({f"{k} Next-1": v[0] for k, v in labels.items()})
            paths.append(draw_voxels(frames, out / f"{name}_3d.png"))
    return paths


def _save(fig: Any, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
