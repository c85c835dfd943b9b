"""FSF-Net, the whole model: ``S_p = P_QF(P_BEV(S), P_VQ(S))``, plus the planning head.

:class:`FSFNet` owns VQ-Mamba (tokenizer and predictor, :class:`~fsfnet.models.predictor.VQMamba`),
the Quality Fusion and the planning head (state-dict prefixes ``vq.tokenizer.``,
``vq.predictor.``, ``fusion.``, ``planning.``); the BEV flow is the Rust engine
:func:`fsfnet.bevflow.forecast` and has no weights.
:meth:`FSFNet.forecast` runs the three, or one of the ablations below, on numpy or torch
input; checkpoints are the files of :mod:`fsfnet.models.checkpoint`.

Variants (paper Table 7):

- ``fsfnet``: BEV flow + VQ-Mamba + Quality Fusion, trajectory from the planning head.
- ``vq-mamba``: the VQ-Mamba forecast alone (no BEV flow), arg-max labels.
- ``bevflow``: the BEV-flow forecast alone (no VQ-Mamba).
- ``no-fusion``: a fixed, non-learned combination of the two coarse forecasts: BEV flow's
  label where it forecasts an occupied voxel, VQ-Mamba's label everywhere else. The warp is
  trusted for what it moves; what it cannot know (newly visible or newly appearing space,
  which it leaves free) comes from VQ-Mamba. (The paper's "w/o Quality-Fusion" put a
  multi-head attention in place of the fusion; this is the parameter-free counterpart.)

Only ``fsfnet`` predicts a trajectory: the planning head reads the fused features.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from torch import Tensor, nn

from fsfnet import bevflow
from fsfnet.arrays import host
from fsfnet.config import STAGES, FSFNetConfig
from fsfnet.ego_motion import future_motion, past_positions
from fsfnet.errors import CheckpointError, InputError
from fsfnet.labels import FREE, NUM_LABELS
from fsfnet.models import checkpoint as checkpoint_file
from fsfnet.models.fusion import QualityFusion
from fsfnet.models.planning import PlanningHead
from fsfnet.models.predictor import Predictor, VQMamba
from fsfnet.models.row_ops import argmax_along
from fsfnet.models.tokenizer import Tokenizer

VARIANTS: tuple[str, ...] = ("fsfnet", "vq-mamba", "bevflow", "no-fusion")
# The last stage each variant needs trained.
VARIANT_NEEDS: dict[str, str] = {
    "fsfnet": "fusion",
    "vq-mamba": "predictor",
    "no-fusion": "predictor",
}


class FSFNet(nn.Module):
    """The FSF-Net model of a :class:`~fsfnet.config.FSFNetConfig`."""

    def __init__(self, cfg: FSFNetConfig) -> None:
        super().__init__()
        if not isinstance(cfg, FSFNetConfig):
            raise InputError(f"FSFNet needs an FSFNetConfig, got {type(cfg).__name__}")
        cfg.check()
        self.cfg = cfg
        history, future, (_, _, height) = cfg.data.history, cfg.data.future, cfg.data.grid
        self.vq = VQMamba(
            cfg.tokenizer, cfg.predictor, height=height, history=history, future=future
        )
        self.fusion = QualityFusion(cfg.fusion, heights=height)
        self.planning = PlanningHead(cfg.planning, feature_dim=cfg.fusion.channels[0])
        # the stages whose weights were trained, when the model came from a stage checkpoint
        # (None: unknown, e.g. a model built in code or saved without a stage)
        self.trained_stages: tuple[str, ...] | None = None

    @property
    def tokenizer(self) -> Tokenizer:
        """The VQ-Mamba tokenizer (stage 1)."""
        return self.vq.tokenizer

    @property
    def predictor(self) -> Predictor:
        """The U-Mamba future-token predictor (stage 2)."""
        return self.vq.predictor

    @property
    def device(self) -> torch.device:
        """The device the weights are on."""
        return next(self.parameters()).device

    # ------------------------------------------------------------------ parts

    def vq_forecast(self, history: Tensor, past_motion: np.ndarray | None = None) -> Tensor:
        """VQ-Mamba: history labels (B, H, X, Y, Z) -> class probabilities (B, F, 18, X, Y, Z).

        ``past_motion`` (here and below): the windows' past relative ego motions
        (B, H - 1, 4, 4), ``rel_motion[:, :H - 1]``, the ego motion the forecast extrapolates
        (:mod:`fsfnet.ego_motion`); None estimates it from the frames (the paper)."""
        return self.vq.forecast_probs(history.long(), past_motion)

    def vq_forecast_with_quality(
        self, history: Tensor, past_motion: np.ndarray | None = None
    ) -> tuple[Tensor, Tensor | None]:
        """What the fusion reads from VQ-Mamba: :meth:`fusion_latents` decoded by
        :meth:`fusion_probs`, and the trust maps."""
        history = history.long()
        latents, quality = self.fusion_latents(history, past_motion)
        return self.fusion_probs(latents, history), quality

    @torch.no_grad()
    def fusion_latents(
        self, history: Tensor, past_motion: np.ndarray | None = None
    ) -> tuple[Tensor | None, Tensor | None]:
        """The fusion's VQ-Mamba input before decoding, small enough to cache per window:
        the code vectors (B, F, h, w, c) of VQ-Mamba's forecast (None for the no-vq ablation,
        ``fusion.vq_input=False``: VQ-Mamba is not run) and, with ``fusion.quality_inputs``,
        the trust maps ``(B, F, 2, X, Y)`` of ``VQMamba.forecast_with_quality`` (the no-vq
        fusion gets the coverage map and a reconstruction map of ones: it reads nothing
        learned), else None."""
        history = history.long()
        cfg = self.cfg.fusion
        if not cfg.vq_input:
            if not cfg.quality_inputs:
                return None, None
            covered = self.vq.coverage(history, past_motion)  # (B, F, X, Y)
            return None, torch.stack([covered, torch.ones_like(covered)], dim=2)
        if cfg.quality_inputs:
            return self.vq.forecast_with_quality(history, past_motion)
        return self.vq.forecast_latents(history, past_motion), None

    def fusion_probs(self, latents: Tensor | None, history: Tensor) -> Tensor:
        """The class probabilities (B, F, 18, X, Y, Z) of :meth:`fusion_latents`' code vectors,
        or for the no-vq ablation (``latents`` None) :meth:`constant_vq_forecast`."""
        if latents is None:
            return self.constant_vq_forecast(history)
        return self.vq.probs_of(latents)

    def constant_vq_forecast(self, history: Tensor) -> Tensor:
        """What the ``no-vq`` fusion (``fusion.vq_input=False``) reads in place of VQ-Mamba's
        forecast: uniform probabilities (B, F, 18, X, Y, Z), the same everywhere."""
        b, _, x, y, z = history.shape
        shape = (b, self.cfg.data.future, NUM_LABELS, x, y, z)
        return torch.full(shape, 1.0 / NUM_LABELS, device=history.device)

    def bev_forecast(
        self, history: np.ndarray, ego_motion: Any = None, past_motion: np.ndarray | None = None
    ) -> np.ndarray:
        """BEV flow: uint8 (B, H, X, Y, Z) -> uint8 (B, F, X, Y, Z), F = ``cfg.data.future``,
        with the motion model ``cfg.fusion.bev_motion``.

        ``ego_motion`` (known future ego motion, in any form :func:`fsfnet.bevflow.forecast`
        accepts for a batch) is handed to the engine unchanged; without it, ``past_motion``
        gives the ego motion :func:`fsfnet.ego_motion.future_motion` extrapolates.
        """
        if ego_motion is None and past_motion is not None:
            ego_motion = future_motion(past_motion, self.cfg.data.future)
        kwargs: dict[str, Any] = {} if ego_motion is None else {"ego_motion": ego_motion}
        motion = cast(bevflow.Motion, self.cfg.fusion.bev_motion)  # checked by FusionConfig
        edge = cast(bevflow.Edge, self.cfg.fusion.bev_edge)
        labels = bevflow.forecast(
            history, steps=self.cfg.data.future, motion=motion, edge=edge, **kwargs
        )
        return np.asarray(labels, dtype=np.uint8)

    # ------------------------------------------------------------------ inference

    @torch.no_grad()
    def forecast(
        self,
        history: np.ndarray | Tensor,
        ego_motion: Any = None,
        return_traj: bool = False,
        history_traj: np.ndarray | Tensor | None = None,
        variant: str = "fsfnet",
        past_motion: np.ndarray | None = None,
    ) -> Any:
        """Forecast the future frames of one sequence (T, X, Y, Z) or a batch (B, T, X, Y, Z).

        ``history`` holds labels 0..17 (numpy or torch, any integer dtype), T =
        ``cfg.data.history`` frames of the configured grid. ``ego_motion`` is known future
        ego motion for the BEV flow (for a batch, with a leading batch axis), e.g. the
        relative motions ``rel_motion[H-1:]`` of a sample. Returns uint8 labels (F, X, Y, Z)
        or (B, F, X, Y, Z), as numpy for numpy input and as a tensor on the input's device
        for tensor input. With ``return_traj`` it returns ``(labels, traj)``, traj float32
        (F, 2) or (B, F, 2) in metres from the planning head, fed with ``history_traj`` ((H, 2)
        or (B, H, 2), the ego's past positions in the last frame's ego frame) or, without it,
        with those of ``past_motion`` or else the ones :func:`estimate_history_traj` finds in
        the frames.
        ``variant`` picks an ablation (see the module doc); only ``fsfnet`` plans.
        ``past_motion`` ((H - 1, 4, 4) or (B, H - 1, 4, 4), ``rel_motion[:H - 1]`` of a
        sample) is the ego motion of the history, for a model with ``data.past_poses``: the
        forecast extrapolates it (:mod:`fsfnet.ego_motion`). Without it the ego motion is
        estimated from the frames, as the paper does (a model trained with past poses then
        warns: it forecasts less well so).
        """
        self.check_variant(variant)
        frames, single = self._history_batch(history)
        past = self._past_motion(past_motion, frames.shape[0], single)
        traj_in = None
        if return_traj:
            if variant != "fsfnet":
                raise InputError(f"return_traj needs variant 'fsfnet', got {variant!r}")
            if history_traj is None and past is not None:
                traj_in = past_positions(past)  # where the poses put the ego, exactly
            elif history_traj is None:
                traj_in = estimate_history_traj(frames)
            else:
                traj_in = _as_numpy(history_traj, "history_traj").astype(np.float32)
                traj_in = traj_in[None] if single else traj_in
        motion = None
        if ego_motion is not None:
            motion = _as_float64(ego_motion, "ego_motion")
            motion = motion[None] if single else motion
        labels, traj = self._run(frames, variant, motion, traj_in, past)

        if isinstance(history, Tensor):
            labels_out: Any = torch.from_numpy(labels).to(history.device)
        else:
            labels_out = labels
        labels_out = labels_out[0] if single else labels_out
        if not return_traj:
            return labels_out
        assert traj is not None
        return labels_out, traj[0] if single else traj

    def check_variant(self, variant: str) -> None:
        """Raise :class:`InputError` unless ``variant`` is one of :data:`VARIANTS` whose
        stages this model holds trained (when it came from a stage checkpoint)."""
        if variant not in VARIANTS:
            raise InputError(f"variant must be one of {VARIANTS}, got {variant!r}")
        needs = VARIANT_NEEDS.get(variant)
        if needs is not None and self.trained_stages is not None:
            if needs not in self.trained_stages:
                have = ", ".join(self.trained_stages) or "none"
                raise InputError(
                    f"method {variant!r} needs the {needs} stage trained, but this checkpoint "
                    f"holds only the stage(s) {have} trained: give the checkpoint of the "
                    f"{needs} stage (OUT/{needs}/best.pt), or train it first"
                )

    @torch.no_grad()
    def _run(
        self,
        history: np.ndarray,
        variant: str,
        ego_motion: Any,
        history_traj: np.ndarray | None,
        past_motion: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Labels uint8 (B, F, X, Y, Z) and, with ``history_traj``, traj float32 (B, F, 2)."""
        was_training = self.training
        self.eval()
        try:
            device = self.device
            traj = None
            if variant == "bevflow":
                return self.bev_forecast(history, ego_motion, past_motion), None
            frames = torch.from_numpy(history).to(device)
            quality = None
            if variant == "fsfnet":  # as the fusion was trained (the no-vq ablation reads no VQ)
                probs, quality = self.vq_forecast_with_quality(frames, past_motion)
            else:
                probs = self.vq_forecast(frames, past_motion)
            if variant == "vq-mamba":
                return _to_labels(argmax_along(probs, 2)), None
            bev = self.bev_forecast(history, ego_motion, past_motion)
            bev_labels = torch.from_numpy(bev).to(device).long()
            if variant == "no-fusion":
                vq = argmax_along(probs, 2)
                return _to_labels(torch.where(bev_labels != FREE, bev_labels, vq)), None
            band_fill = self.untrusted_band_fill(frames, bev_labels)
            fused, _ = self.fusion(bev_labels, probs, quality=quality, band_fill=band_fill)
            if history_traj is not None:
                past = torch.from_numpy(history_traj).to(device)
                traj = self.planning(fused.features, past)[0].float().cpu().numpy()
            return _to_labels(argmax_along(fused.logits, 2)), traj
        finally:
            self.train(was_training)

    def untrusted_band_fill(self, history: Tensor, bev_labels: Tensor) -> Tensor | None:
        """The labels (B, F, X, Y, Z) the fusion puts in the band entering the grid of a
        window it does not trust (``fusion.trust_floor``), from the ``history`` (B, H, X, Y, Z)
        and the BEV-flow input ``bev_labels`` (B, F, X, Y, Z): the input's own guess where it
        extends the edge, else the last frame's own columns (what its ego-aligned warp holds
        there); None without a floor."""
        if self.cfg.fusion.trust_floor <= 0:
            return None
        if self.cfg.fusion.bev_edge == "extend":
            return bev_labels
        return history[:, -1:].long().expand_as(bev_labels)

    def _past_motion(self, past_motion: Any, batch: int, single: bool) -> np.ndarray | None:
        """Validate ``past_motion``; return float64 (B, H - 1, 4, 4) or None."""
        steps = self.cfg.data.history - 1
        if past_motion is None:
            if self.cfg.data.past_poses:
                warnings.warn(
                    "this model was trained with past ego poses (data.past_poses) but "
                    "forecast got no past_motion: the ego motion is estimated from the frames",
                    stacklevel=3,
                )
            return None
        given = _as_float64(past_motion, "past_motion")
        past = given[None] if single else given
        if past.shape != (batch, steps, 4, 4):
            raise InputError(
                f"past_motion must be ({steps}, 4, 4) per sequence (rel_motion[:H - 1]), got "
                f"{given.shape} for {batch} sequence(s)"
            )
        if not np.all(np.isfinite(past)):
            raise InputError("past_motion: expected finite values, found NaN or inf")
        return past

    def _history_batch(self, history: np.ndarray | Tensor) -> tuple[np.ndarray, bool]:
        """Validate ``history``; return uint8 (B, T, X, Y, Z) and whether it was one sequence."""
        array = _as_numpy(history, "history")
        if array.dtype == np.bool_ or not np.issubdtype(array.dtype, np.integer):
            raise InputError(f"history must hold integer labels 0..17, got dtype {array.dtype}")
        if array.ndim not in (4, 5):
            raise InputError(f"history must be (T, X, Y, Z) or (B, T, X, Y, Z), got {array.shape}")
        single = array.ndim == 4
        array = array[None] if single else array
        if array.shape[0] == 0:
            raise InputError(f"history: the batch is empty, got shape {array.shape}")
        expected = (self.cfg.data.history, *self.cfg.data.grid)
        if tuple(array.shape[1:]) != expected:
            raise InputError(
                f"history must hold {expected[0]} frames of grid {expected[1:]}, i.e. "
                f"(B, {', '.join(map(str, expected))}), got {array.shape}"
            )
        if array.size and (array.min() < 0 or array.max() >= NUM_LABELS):
            raise InputError(f"history labels must be in 0..{NUM_LABELS - 1}")
        return np.ascontiguousarray(array, dtype=np.uint8), single

    # ------------------------------------------------------------------ checkpoints

    def checkpoint(
        self,
        stage: str | None = None,
        step: int = 0,
        epoch: int = 0,
        optimizer: dict[str, Any] | None = None,
        scheduler: dict[str, Any] | None = None,
        metrics: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """The checkpoint dict of :mod:`fsfnet.models.checkpoint` (weights on the CPU).

        ``stage`` is the last stage trained (default: the one the model was loaded with, or
        "" when unknown); evaluation refuses a variant whose stage it does not hold.
        """
        if stage is None:
            stage = self.trained_stages[-1] if self.trained_stages else ""
        return checkpoint_file.make(
            self,
            self.cfg.to_dict(),
            stage=stage,
            step=step,
            epoch=epoch,
            optimizer=optimizer,
            scheduler=scheduler,
            metrics=metrics,
        )

    def save(self, path: str | Path, **fields: Any) -> None:
        """Write a checkpoint to ``path`` atomically; ``fields`` as in :meth:`checkpoint`."""
        checkpoint_file.write(path, self.checkpoint(**fields))

    @classmethod
    def from_checkpoint(
        cls, checkpoint: dict[str, Any], device: str | torch.device | None = None
    ) -> FSFNet:
        """The model of a checkpoint dict, weights loaded strictly, on ``device`` (default:
        CUDA when available, else the CPU)."""
        checkpoint_file.check_layout(checkpoint)
        try:
            model = cls(FSFNetConfig.from_dict(checkpoint["config"]))
        except (KeyError, TypeError, InputError) as err:
            raise CheckpointError(f"checkpoint config is invalid: {err}") from err
        checkpoint_file.load_weights(model, checkpoint)
        stage = checkpoint.get("stage")
        if stage in STAGES:
            model.trained_stages = STAGES[: STAGES.index(stage) + 1]
        return model.to(_default_device(device))

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device | None = None) -> FSFNet:
        """Load a model saved by :meth:`save` (or by the trainer) in one call."""
        checkpoint = checkpoint_file.read(path)
        try:
            return cls.from_checkpoint(checkpoint, device)
        except CheckpointError as err:
            raise CheckpointError(f"{path}: {err}") from err


def estimate_history_traj(history: np.ndarray) -> np.ndarray:
    """Past ego positions float32 (B, H, 2) in the last frame's ego frame, from the frames.

    The BEV-flow homography between consecutive height maps is the motion of the static
    world; in metric coordinates it maps ego frame t-1 to ego frame t, so chaining them from
    the last frame back places every past ego origin. ``history`` is uint8 (B, H, X, Y, Z).
    """
    from fsfnet.geometry import pixel_to_metric

    b, h = history.shape[:2]
    to_metric = pixel_to_metric(history.shape[2:4])
    to_pixel = np.linalg.inv(to_metric)
    traj = np.zeros((b, h, 2), dtype=np.float32)
    for i in range(b):
        heights = bevflow.height_map(history[i])  # (H, X, Y)
        chain = np.eye(3)  # ego frame t -> ego frame H-1, metric
        for t in range(h - 1, 0, -1):
            homography, _ = bevflow.estimate_homography(heights[t - 1], heights[t])
            chain = chain @ (to_metric @ np.asarray(homography) @ to_pixel)
            origin = chain @ np.array([0.0, 0.0, 1.0])
            traj[i, t - 1] = origin[:2] / origin[2]
    return traj


def _as_numpy(value: Any, name: str) -> np.ndarray:
    array = host(value)
    if isinstance(array, np.ndarray):
        return array
    raise InputError(f"{name} must be a numpy array or a torch tensor, got {type(value).__name__}")


def _as_float64(value: Any, name: str) -> np.ndarray:
    try:
        return np.asarray(host(value), dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise InputError(f"{name} must be an array of numbers, got {type(value).__name__}") from err


def _to_labels(labels: Tensor) -> np.ndarray:
    return labels.to(torch.uint8).cpu().numpy()


def _default_device(device: str | torch.device | None) -> torch.device:
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        chosen = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise InputError(f"device must be cpu, cuda or cuda:N, got {device!r}") from err
    if chosen.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device!r} was asked for but no CUDA device is available")
    return chosen
