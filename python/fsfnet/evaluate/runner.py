"""Run forecasting methods over a split and accumulate occupancy and planning metrics.

``evaluate(dataset_or_loader, methods, protocol)`` is a plain function: the CLI, the demo
and notebooks call it the same way.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from fsfnet.errors import InputError
from fsfnet.evaluate.methods import Method
from fsfnet.metrics import MetricsReport, OccupancyMetrics
from fsfnet.planning_metrics import (
    PlanningMetrics,
    PlanningReport,
    boxes_map,
    constant_acceleration,
    constant_velocity,
    obstacle_map,
    obstacles_in_reference_frame,
)

# Non-learned planners scored beside every trajectory a method returns.
BASELINE_PLANNERS = {
    "constant-velocity": constant_velocity,
    "constant-acceleration": constant_acceleration,
}
BOXES_KEY = "future_boxes"  # optional (B, F, N, 5) agent boxes x, y, yaw, length, width


@dataclass
class Example:
    """One sample kept for pictures: its arrays and every method's prediction."""

    sample: dict[str, Any]
    labels: dict[str, np.ndarray]  # method -> (F, X, Y, Z)
    trajs: dict[str, np.ndarray] = field(default_factory=dict)  # method -> (F, 2)


@dataclass
class Results:
    """Scores of every method on one split, in the schema of docs/contracts.md "Results files"."""

    protocol: str
    history: int
    future: int
    samples: int
    methods: dict[str, MetricsReport]
    planning: dict[str, PlanningReport]
    planning_box: str = "rotated"
    examples: list[Example] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """The ``results.json`` document."""
        return {
            "protocol": self.protocol,
            "history": self.history,
            "future": self.future,
            "samples": self.samples,
            "methods": {
                name: [h.to_dict() for h in report.horizons]
                for name, report in self.methods.items()
            },
            "summary": {name: report.summary for name, report in self.methods.items()},
            "planning": {name: report.to_dict() for name, report in self.planning.items()},
            "planning_box": self.planning_box,
        }


def evaluate(
    data: Any,
    methods: Sequence[Method],
    protocol: str = "occworld",
    *,
    batch_size: int = 1,
    limit: int | None = None,
    keep_examples: int = 0,
    ego_box: str = "rotated",
    progress: bool = True,
) -> Results:
    """Score ``methods`` on ``data``.

    ``data`` is a dataset (``len`` and ``[i]`` giving sample dicts, e.g.
    :class:`fsfnet.data.occ3d.OccWindows`), batched here by ``batch_size``, or any iterable
    of batch dicts (e.g. a DataLoader; tensors become numpy). ``limit`` caps the samples;
    ``keep_examples`` keeps the first N samples with their predictions for pictures.
    Planning is scored for every method that returns a trajectory, beside the
    constant-velocity and constant-acceleration baselines.
    """
    if not methods:
        raise InputError("methods must name at least one method")
    names = [m.name for m in methods]
    if len(set(names)) != len(names):
        raise InputError(f"method names must be unique, got {names}")
    if limit is not None and limit < 1:
        raise InputError(f"limit must be a positive number of samples, got {limit}")
    occupancy: dict[str, OccupancyMetrics] = {}
    planning: dict[str, PlanningMetrics] = {}
    examples: list[Example] = []
    history = future = samples = 0
    total = _length(data, batch_size, limit)
    bar = tqdm(total=total, desc="eval", unit="sample", disable=None if progress else True)
    for batch in _batches(data, batch_size, limit):
        history, future = batch["history"].shape[1], batch["future"].shape[1]
        if not occupancy:
            occupancy = {n: OccupancyMetrics(future, protocol) for n in names}
        obstacles = _obstacles(batch)
        gt_traj = batch.get("future_traj")
        planned = {
            name: planner(batch["history_traj"], future)
            for name, planner in BASELINE_PLANNERS.items()
        }
        predicted: dict[str, np.ndarray] = {}
        for method in methods:
            prediction = method.predict(batch)
            labels = np.asarray(prediction.labels)
            if labels.shape != batch["future"].shape:
                raise InputError(
                    f"method {method.name!r} returned labels {labels.shape}, expected "
                    f"{batch['future'].shape}"
                )
            occupancy[method.name].update(labels, batch["future"], batch.get("mask_camera"))
            predicted[method.name] = labels
            if prediction.traj is not None:
                planned[method.name] = np.asarray(prediction.traj)
        if gt_traj is not None:
            for name, traj in planned.items():
                if name not in planning:
                    planning[name] = PlanningMetrics(future, box=ego_box)
                planning[name].update(traj, gt_traj, obstacles)
        n = batch["history"].shape[0]
        for i in range(min(n, keep_examples - len(examples))):
            examples.append(
                Example(
                    sample={k: v[i] for k, v in batch.items()},
                    labels={k: v[i] for k, v in predicted.items()},
                    trajs={k: np.asarray(v[i]) for k, v in planned.items()},
                )
            )
        samples += n
        bar.update(n)
    bar.close()
    if samples == 0:
        raise InputError("the data yielded no sample to evaluate")
    # the baseline planner goes last in tables
    ordered = {k: v for k, v in planning.items() if k not in BASELINE_PLANNERS}
    ordered.update({k: planning[k] for k in BASELINE_PLANNERS if k in planning})
    return Results(
        protocol=protocol,
        history=history,
        future=future,
        samples=samples,
        methods={n: occupancy[n].compute() for n in names},
        planning={n: p.compute() for n, p in ordered.items()},
        planning_box=ego_box,
        examples=examples,
    )


def _obstacles(batch: dict[str, Any]) -> np.ndarray:
    """Ground-truth BEV obstacle map per future frame in the frame of the trajectories (the
    last history frame; each future frame as stored when the batch has no ``ego_poses``),
    with agent boxes, given in that frame, where the batch has them."""
    obstacles = obstacle_map(batch["future"])
    if "ego_poses" in batch:
        obstacles = obstacles_in_reference_frame(obstacles, batch["ego_poses"])
    if BOXES_KEY in batch:
        obstacles |= boxes_map(batch[BOXES_KEY], obstacles.shape[-2:])
    return obstacles


def _batches(data: Any, batch_size: int, limit: int | None) -> Iterator[dict[str, Any]]:
    if batch_size < 1:
        raise InputError(f"batch_size must be positive, got {batch_size}")
    if _is_dataset(data):
        count = len(data) if limit is None else min(limit, len(data))
        for start in range(0, count, batch_size):
            yield collate_numpy([data[i] for i in range(start, min(start + batch_size, count))])
        return
    if not isinstance(data, Iterable):
        raise InputError(f"data must be a dataset or an iterable of batches, got {type(data)}")
    seen = 0
    for batch in data:
        numpy_batch = {k: _to_numpy(v) for k, v in batch.items()}
        if limit is not None:
            keep = limit - seen
            if keep <= 0:
                return
            numpy_batch = {k: v[:keep] for k, v in numpy_batch.items()}
        seen += numpy_batch["history"].shape[0]
        yield numpy_batch


def collate_numpy(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack sample dicts into a numpy batch (strings and ints become lists)."""
    out: dict[str, Any] = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        out[key] = np.stack(values) if isinstance(values[0], np.ndarray) else list(values)
    return out


def _is_dataset(data: Any) -> bool:
    """A sequence of samples (``history`` (H, X, Y, Z)), not of batches or a loader."""
    if isinstance(data, dict) or not (hasattr(data, "__getitem__") and hasattr(data, "__len__")):
        return False
    return len(data) == 0 or np.ndim(data[0]["history"]) == 4


def _to_numpy(value: Any) -> Any:
    if hasattr(value, "detach"):
        return value.detach().cpu().numpy()
    return value


def _length(data: Any, batch_size: int, limit: int | None) -> int | None:
    try:
        n = len(data)
    except TypeError:
        return limit
    if not _is_dataset(data):
        n *= getattr(data, "batch_size", None) or batch_size  # a loader: len counts batches
    return n if limit is None else min(n, limit)
