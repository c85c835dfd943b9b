"""Forecasting methods behind one interface, so the runner can score them side by side.

A method takes a batch (the sample dict of docs/contracts.md, stacked along a batch axis,
as numpy arrays) and returns a :class:`Prediction`. ``build_method`` makes them by name:
``copy``, ``bevflow``, ``bevflow-cv``, ``bevflow-instances``, ``bevflow-poses``,
``bevflow-instances-poses``, each BEV flow also with ``-edge`` (the band entering the grid
extended from its edge, ``bevflow.forecast``'s ``edge="extend"``), and the learned ones from a
checkpoint (:class:`ModelMethod`, over ``FSFNet.forecast``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from fsfnet.arrays import host
from fsfnet.ego_motion import future_motion, past_ego_motion
from fsfnet.errors import InputError

if TYPE_CHECKING:
    from fsfnet.models.fsfnet import FSFNet

BASELINES: tuple[str, ...] = (
    "copy",
    "bevflow",
    "bevflow-cv",
    "bevflow-instances",
    "bevflow-poses",
    "bevflow-instances-poses",
)
EDGE_SUFFIX = "-edge"  # any BEV-flow baseline with the band extended from the grid's edge
DISPLAY_NAMES: dict[str, str] = {
    "copy": "Copy-Paste",
    "bevflow": "BEV-Flow",
    "bevflow-cv": "BEV-Flow (const. vel.)",
    "bevflow-instances": "BEV-Flow (per object)",
    "bevflow-poses": "BEV-Flow (past poses)",
    "bevflow-instances-poses": "BEV-Flow (per object, past poses)",
    "vq-mamba": "VQ-Mamba",
    "fsfnet": "FSF-Net",
    "no-fusion": "w/o Quality-Fusion",
    "no-vq": "FSF-Net w/o VQ-Mamba",
    "fsfnet-instances": "FSF-Net, per-object BEV flow",
    "fsfnet-last-pair": "FSF-Net, single-homography BEV flow",
    "fsfnet-free-edge": "FSF-Net, band left free",
    "fsfnet-extend-edge": "FSF-Net, band extended",
    "constant-velocity": "Constant velocity",
    "constant-acceleration": "Constant acceleration",
}


@dataclass
class Prediction:
    """A method's forecast for a batch."""

    labels: np.ndarray  # uint8 (B, F, X, Y, Z)
    traj: np.ndarray | None = None  # float32 (B, F, 2), planning


class Method(Protocol):
    """Anything with a ``name`` and ``predict(batch) -> Prediction``."""

    name: str

    def predict(self, batch: dict[str, Any]) -> Prediction: ...


def future_steps(batch: dict[str, Any], default: int = 4) -> int:
    """How many frames to forecast: the batch's future length when it has one."""
    if "future" in batch:
        return int(np.shape(batch["future"])[1])
    if "future_traj" in batch:
        return int(np.shape(batch["future_traj"])[1])
    return default


def history_of(batch: dict[str, Any]) -> np.ndarray:
    """The batch's history as a uint8 ``(B, H, X, Y, Z)`` numpy array."""
    history = np.asarray(batch["history"])
    if history.ndim != 5 or history.dtype != np.uint8:
        raise InputError(f"batch['history'] must be uint8 (B, H, X, Y, Z), got {history.shape}")
    return history


def future_ego_motion(batch: dict[str, Any], history: int) -> np.ndarray:
    """The batch's known future ego motion ``rel_motion[:, H-1:]``, float64 (B, F, 4, 4)."""
    if "rel_motion" not in batch:
        raise InputError("ego_motion=True needs batch['rel_motion'] (B, H + F - 1, 4, 4)")
    return np.asarray(batch["rel_motion"], dtype=np.float64)[:, history - 1 :]


class CopyLast:
    """Copy-Paste: the last history frame repeated for every future frame (no trajectory)."""

    name = "copy"

    def predict(self, batch: dict[str, Any]) -> Prediction:
        history = history_of(batch)
        steps = future_steps(batch)
        return Prediction(labels=np.repeat(history[:, -1:], steps, axis=1))


class BEVFlow:
    """The coarse BEV-flow forecast of :func:`fsfnet.bevflow.forecast` (no learning).

    ``ego_motion=True`` hands the batch's known future ego motion
    (``rel_motion[:, H-1:]``) to the engine, as the peers that use future poses do;
    ``past_poses=True`` the future motion :func:`fsfnet.ego_motion.future_motion`
    extrapolates from the past ego poses (``rel_motion[:, :H-1]``), which a vehicle knows.
    ``edge`` is the engine's: what the band entering the grid holds.
    """

    def __init__(
        self,
        name: str,
        motion: str | None = None,
        ego_motion: bool = False,
        past_poses: bool = False,
        edge: str = "free",
    ) -> None:
        self.name = name
        self.motion = motion
        self.ego_motion = ego_motion
        self.past_poses = past_poses
        self.edge = edge

    def predict(self, batch: dict[str, Any]) -> Prediction:
        from fsfnet import bevflow

        history = history_of(batch)
        steps = future_steps(batch)
        kwargs: dict[str, Any] = {"edge": self.edge}
        if self.motion is not None:
            kwargs["motion"] = self.motion
        if self.ego_motion:
            kwargs["ego_motion"] = future_ego_motion(batch, history.shape[1])
        elif self.past_poses:
            past = past_ego_motion(batch, history.shape[1])
            kwargs["ego_motion"] = future_motion(past, steps)
        labels = bevflow.forecast(history, steps=steps, **kwargs)
        return Prediction(labels=np.asarray(labels, dtype=np.uint8))


class ModelMethod:
    """Variant ``name`` of an FSF-Net model (``FSFNet.forecast``'s ``variant``).

    ``ego_motion=True`` hands the batch's known future ego motion to the BEV flow; ``fsfnet``
    also plans, from the batch's ``history_traj`` when it has one. A model with
    ``data.past_poses`` reads the batch's past ego motion.
    """

    def __init__(self, model: FSFNet, name: str, ego_motion: bool = False) -> None:
        model.check_variant(name)  # an unknown or untrained variant fails before the data
        self.model = model
        self.name = name
        self.ego_motion = ego_motion

    def predict(self, batch: dict[str, Any]) -> Prediction:
        history = np.asarray(host(batch["history"]))  # any integer labels; forecast checks
        history_len = self.model.cfg.data.history
        motion = future_ego_motion(batch, history_len) if self.ego_motion else None
        past_motion = None
        if self.model.cfg.data.past_poses and "rel_motion" in batch:  # else estimated (warns)
            past_motion = past_ego_motion(batch, history_len)
        past = None
        if self.name == "fsfnet" and "history_traj" in batch:
            past = np.asarray(batch["history_traj"], dtype=np.float32)
        forecast = self.model.forecast(
            history,
            motion,
            return_traj=past is not None,
            history_traj=past,
            variant=self.name,
            past_motion=past_motion,
        )
        if past is None:
            return Prediction(labels=forecast)
        labels, traj = forecast
        return Prediction(labels=labels, traj=traj)


@dataclass
class Renamed:
    """A method reported under another name, e.g. FSF-Net of an ablation's checkpoint."""

    name: str
    method: Method

    def predict(self, batch: dict[str, Any]) -> Prediction:
        return self.method.predict(batch)


def build_method(
    name: str,
    checkpoint: str | None = None,
    device: str | None = None,
    ego_motion: bool = False,
) -> Method:
    """A forecasting method by name.

    ``copy``, ``bevflow``, ``bevflow-cv``, ``bevflow-instances`` (movers carried by their
    own motion), ``bevflow-poses`` (the ego motion from the past poses) and
    ``bevflow-instances-poses`` (both) need nothing, nor does any of these BEV flows named
    with ``-edge`` (the band entering the grid extended from its edge); any other name
    (``fsfnet``, ``vq-mamba``, ``no-fusion``...) is a learned method of the FSF-Net
    ``checkpoint``.
    """
    base = name.removesuffix(EDGE_SUFFIX)
    if base != name and base.startswith("bevflow") and base in BASELINES:
        method = build_method(base, ego_motion=ego_motion)
        assert isinstance(method, BEVFlow)
        return BEVFlow(name, method.motion, method.ego_motion, method.past_poses, edge="extend")
    if name == "copy":
        return CopyLast()
    if name == "bevflow":
        return BEVFlow("bevflow", ego_motion=ego_motion)
    if name == "bevflow-cv":
        return BEVFlow("bevflow-cv", motion="constant-velocity", ego_motion=ego_motion)
    if name == "bevflow-instances":
        return BEVFlow("bevflow-instances", motion="instances", ego_motion=ego_motion)
    if name == "bevflow-poses":
        return BEVFlow("bevflow-poses", ego_motion=ego_motion, past_poses=True)
    if name == "bevflow-instances-poses":
        return BEVFlow(name, motion="instances", ego_motion=ego_motion, past_poses=True)
    from fsfnet.models.fsfnet import VARIANTS, FSFNet  # lazily: imports torch

    learned = tuple(v for v in VARIANTS if v not in BASELINES)
    if name not in learned:
        raise InputError(
            f"unknown method {name!r}; the baselines are {', '.join(BASELINES)} (each BEV "
            f"flow also with {EDGE_SUFFIX}) and the learned methods (with --checkpoint) are "
            f"{', '.join(learned)}"
        )
    if checkpoint is None:
        raise InputError(
            f"method {name!r} is learned and needs a checkpoint; the baselines are {BASELINES}"
        )

    return ModelMethod(FSFNet.load(checkpoint, device), name, ego_motion=ego_motion)


def input_baseline(past_poses: bool, bev_motion: str, bev_edge: str = "free") -> str:
    """The baseline that is FSF-Net's BEV-flow input with no learning, for a model with
    ``data.past_poses``, ``fusion.bev_motion`` and ``fusion.bev_edge``: the row its margins
    are taken against."""
    if past_poses:  # the known ego motion replaces the estimated one, whatever estimates it
        name = "bevflow-instances-poses" if bev_motion == "instances" else "bevflow-poses"
    else:
        name = {"instances": "bevflow-instances", "constant-velocity": "bevflow-cv"}.get(
            bev_motion, "bevflow"
        )
    return name + EDGE_SUFFIX if bev_edge == "extend" else name


def display_name(name: str) -> str:
    """The paper's name of a method (``copy`` -> ``Copy-Paste``)."""
    base = name.removesuffix(EDGE_SUFFIX)
    if base != name and base.startswith("bevflow") and base in DISPLAY_NAMES:
        shown = DISPLAY_NAMES[base]
        return (
            f"{shown[:-1]}, edge extended)" if shown.endswith(")") else f"{shown} (edge extended)"
        )
    return DISPLAY_NAMES.get(name, name)
