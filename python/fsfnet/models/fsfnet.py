"""FSF-Net, the whole model: ``S_p = P_QF(P_BEV(S), P_VQ(S))``, plus the planning head.

:class:`FSFNet` owns VQ-Mamba (tokenizer and predictor, :class:`~fsfnet.models.predictor.VQMamba`),
the Quality Fusion and the planning head (state-dict prefixes ``vq.tokenizer.``,
``vq.predictor.``, ``fusion.``, ``planning.``); the BEV flow is the Rust engine
:func:`fsfnet.bevflow.forecast` and has no weights.
:meth:`FSFNet.forecast` runs the three on numpy or torch input; :meth:`FSFNet.method` gives
the evaluator the model and its ablations behind one interface; checkpoints follow
docs/internals.md "Checkpoints".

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

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from fsfnet import bevflow
from fsfnet.config import FSFNetConfig
from fsfnet.errors import CheckpointError, InputError
from fsfnet.labels import FREE, NUM_LABELS
from fsfnet.models.fusion import QualityFusion
from fsfnet.models.planning import PlanningHead
from fsfnet.models.predictor import Predictor, VQMamba
from fsfnet.models.tokenizer import Tokenizer
from fsfnet.train.config import STAGES  # a stage's checkpoint holds it and those before trained

CHECKPOINT_FORMAT = "fsfnet-checkpoint"
CHECKPOINT_VERSION = 1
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
        _check_config(cfg)
        self.cfg = cfg
        self.vq = VQMamba(cfg.tokenizer, cfg.predictor)
        self.fusion = QualityFusion(cfg.fusion)
        self.planning = PlanningHead(cfg.planning)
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

    def vq_forecast(self, history: Tensor) -> Tensor:
        """VQ-Mamba: history labels (B, H, X, Y, Z) -> class probabilities (B, F, 18, X, Y, Z)."""
        probs = self.vq.forecast_probs(history.long())
        if probs.shape[1] != self.cfg.data.future:
            raise InputError(
                f"VQ-Mamba forecasts {probs.shape[1]} frames but data.future is "
                f"{self.cfg.data.future}: make the predictor's config agree"
            )
        return probs

    def vq_forecast_with_quality(self, history: Tensor) -> tuple[Tensor, Tensor | None]:
        """What the fusion reads from VQ-Mamba: :meth:`vq_forecast` (or, for the no-vq
        ablation, :meth:`constant_vq_forecast`) and, with ``fusion.quality_inputs``, the trust
        maps ``(B, F, 2, X, Y)`` of ``VQMamba.forecast_with_quality`` (the no-vq fusion gets
        the coverage map and a reconstruction map of ones: it reads nothing learned)."""
        history = history.long()
        if not self.cfg.fusion.quality_inputs:
            if not self.cfg.fusion.vq_input:
                return self.constant_vq_forecast(history), None
            return self.vq_forecast(history), None
        if not self.cfg.fusion.vq_input:
            covered = self.vq.coverage(history)  # (B, F, X, Y)
            quality = torch.stack([covered, torch.ones_like(covered)], dim=2)
            return self.constant_vq_forecast(history), quality
        latents, quality = self.vq.forecast_with_quality(history)
        return self.vq.probs_of(latents), quality

    def constant_vq_forecast(self, history: Tensor) -> Tensor:
        """What the ``no-vq`` fusion (``fusion.vq_input=False``) reads in place of VQ-Mamba's
        forecast: uniform probabilities (B, F, 18, X, Y, Z), the same everywhere."""
        b, _, x, y, z = history.shape
        shape = (b, self.cfg.data.future, NUM_LABELS, x, y, z)
        return torch.full(shape, 1.0 / NUM_LABELS, device=history.device)

    def bev_forecast(self, history: np.ndarray, ego_motion: Any = None) -> np.ndarray:
        """BEV flow: uint8 (B, H, X, Y, Z) -> uint8 (B, F, X, Y, Z), F = ``cfg.data.future``,
        with the motion model ``cfg.fusion.bev_motion``.

        ``ego_motion`` (known future ego motion, in any form :func:`fsfnet.bevflow.forecast`
        accepts for a batch) is handed to the engine unchanged.
        """
        kwargs: dict[str, Any] = {} if ego_motion is None else {"ego_motion": ego_motion}
        motion = self.cfg.fusion.bev_motion
        labels = bevflow.forecast(history, steps=self.cfg.data.future, motion=motion, **kwargs)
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
        with the past positions :func:`estimate_history_traj` finds in the frames.
        ``variant`` picks an ablation (see the module doc); only ``fsfnet`` plans.
        """
        frames, single = self._history_batch(history)
        traj_in = None
        if return_traj:
            if variant != "fsfnet":
                raise InputError(f"return_traj needs variant 'fsfnet', got {variant!r}")
            if history_traj is None:
                traj_in = estimate_history_traj(frames)
            else:
                traj_in = _as_numpy(history_traj, "history_traj").astype(np.float32)
                traj_in = traj_in[None] if single else traj_in
        motion = None
        if ego_motion is not None:
            motion = _as_float64(ego_motion, "ego_motion")
            motion = motion[None] if single else motion
        labels, traj = self._run(frames, variant, motion, traj_in)

        if isinstance(history, Tensor):
            labels_out: Any = torch.from_numpy(labels).to(history.device)
        else:
            labels_out = labels
        labels_out = labels_out[0] if single else labels_out
        if not return_traj:
            return labels_out
        assert traj is not None
        return labels_out, traj[0] if single else traj

    def method(self, name: str, ego_motion: bool = False) -> ModelMethod:
        """The evaluator's interface to variant ``name`` (one of :data:`VARIANTS`).

        ``ego_motion=True`` hands the batch's known future ego motion ``rel_motion[:, H-1:]``
        to the BEV flow.
        """
        if name not in VARIANTS:
            raise InputError(f"method must be one of {VARIANTS}, got {name!r}")
        needs = VARIANT_NEEDS.get(name)
        if needs is not None and self.trained_stages is not None:
            if needs not in self.trained_stages:
                have = ", ".join(self.trained_stages) or "none"
                raise InputError(
                    f"method {name!r} needs the {needs} stage trained, but this checkpoint "
                    f"holds only the stage(s) {have} trained: give the checkpoint of the "
                    f"{needs} stage (OUT/{needs}/best.pt), or train it first"
                )
        return ModelMethod(name=name, model=self, ego_motion=ego_motion)

    @torch.no_grad()
    def _run(
        self,
        history: np.ndarray,
        variant: str,
        ego_motion: Any,
        history_traj: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Labels uint8 (B, F, X, Y, Z) and, with ``history_traj``, traj float32 (B, F, 2)."""
        if variant not in VARIANTS:
            raise InputError(f"variant must be one of {VARIANTS}, got {variant!r}")
        was_training = self.training
        self.eval()
        try:
            device = self.device
            traj = None
            if variant == "bevflow":
                return self.bev_forecast(history, ego_motion), None
            frames = torch.from_numpy(history).to(device)
            quality = None
            if variant == "fsfnet":  # the no-vq ablation reads no VQ
                probs, quality = self.vq_forecast_with_quality(frames)
            else:
                probs = self.vq_forecast(frames)
            if variant == "vq-mamba":
                return _to_labels(probs.argmax(dim=2)), None
            bev = self.bev_forecast(history, ego_motion)
            bev_labels = torch.from_numpy(bev).to(device).long()
            if variant == "no-fusion":
                vq = probs.argmax(dim=2)
                return _to_labels(torch.where(bev_labels != FREE, bev_labels, vq)), None
            fused, _ = self.fusion(bev_labels, probs, quality=quality)
            if history_traj is not None:
                past = torch.from_numpy(history_traj).to(device)
                traj = self.planning(fused.features, past)[0].float().cpu().numpy()
            return _to_labels(fused.logits.argmax(dim=2)), traj
        finally:
            self.train(was_training)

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
        """The checkpoint dict of docs/internals.md "Checkpoints" (weights on the CPU).

        ``stage`` is the last stage trained (default: the one the model was loaded with, or
        "" when unknown); evaluation refuses a variant whose stage it does not hold.
        """
        if stage is None:
            stage = self.trained_stages[-1] if self.trained_stages else ""
        return {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": self.cfg.to_dict(),
            "stage": stage,
            "step": step,
            "epoch": epoch,
            "model": {k: v.detach().cpu() for k, v in self.state_dict().items()},
            "optimizer": optimizer,
            "scheduler": scheduler,
            "metrics": metrics or {},
        }

    def save(self, path: str | Path, **fields: Any) -> None:
        """Write a checkpoint to ``path``; ``fields`` as in :meth:`checkpoint` (stage, step...)."""
        torch.save(self.checkpoint(**fields), Path(path))

    @classmethod
    def from_checkpoint(
        cls, checkpoint: dict[str, Any], device: str | torch.device | None = None
    ) -> FSFNet:
        """The model of a checkpoint dict, weights loaded strictly, on ``device`` (default:
        CUDA when available, else the CPU)."""
        if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(f"not an fsfnet checkpoint (no format {CHECKPOINT_FORMAT!r})")
        if checkpoint.get("version") != CHECKPOINT_VERSION:
            raise CheckpointError(
                f"checkpoint version {checkpoint.get('version')!r} is not supported "
                f"(this fsfnet reads version {CHECKPOINT_VERSION})"
            )
        try:
            model = cls(FSFNetConfig.from_dict(checkpoint["config"]))
        except (KeyError, TypeError, InputError) as err:
            raise CheckpointError(f"checkpoint config is invalid: {err}") from err
        try:
            model.load_state_dict(checkpoint["model"], strict=True)
        except (KeyError, RuntimeError, TypeError, AttributeError) as err:
            raise CheckpointError(f"checkpoint weights do not match the model: {err}") from err
        check_finite(checkpoint["model"], "checkpoint")
        stage = checkpoint.get("stage")
        if stage in STAGES:
            model.trained_stages = STAGES[: STAGES.index(stage) + 1]
        return model.to(_default_device(device))

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device | None = None) -> FSFNet:
        """Load a model saved by :meth:`save` (or by the trainer) in one call."""
        path = Path(path)
        if path.is_dir():
            raise CheckpointError(f"checkpoint {path} is a folder, not a checkpoint file")
        if not path.is_file():
            raise CheckpointError(f"checkpoint file {path} does not exist")
        try:
            checkpoint = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # torch raises several types for a file it cannot read
            raise CheckpointError(
                f"cannot read checkpoint {path}: not a torch checkpoint ({type(err).__name__})"
            ) from err
        try:
            return cls.from_checkpoint(checkpoint, device)
        except CheckpointError as err:
            raise CheckpointError(f"{path}: {err}") from err


@dataclass
class ModelMethod:
    """One variant of a model behind the evaluator's ``Method`` interface."""

    name: str
    model: FSFNet
    ego_motion: bool = False

    def predict(self, batch: dict[str, Any]) -> Any:
        """Forecast a batch (docs/internals.md "A sample", stacked) -> ``Prediction``."""
        from fsfnet.evaluate.methods import Prediction

        history, _ = self.model._history_batch(batch["history"])
        motion = None
        if self.ego_motion:
            if "rel_motion" not in batch:
                raise InputError("ego_motion=True needs batch['rel_motion'] (B, H + F - 1, 4, 4)")
            rel = _as_numpy(batch["rel_motion"], "rel_motion").astype(np.float64)
            motion = rel[:, history.shape[1] - 1 :]
        past = None
        if self.name == "fsfnet" and "history_traj" in batch:
            past = _as_numpy(batch["history_traj"], "history_traj").astype(np.float32)
        labels, traj = self.model._run(history, self.name, motion, past)
        return Prediction(labels=labels, traj=traj)


def check_finite(state: dict[str, Any], what: str) -> None:
    """Raise :class:`CheckpointError` naming the floating-point tensors of a state dict
    that hold NaN or inf (``what`` names the checkpoint in the message)."""
    bad = [
        name
        for name, value in state.items()
        if isinstance(value, Tensor)
        and value.is_floating_point()
        and not bool(torch.isfinite(value).all())
    ]
    if bad:
        raise CheckpointError(
            f"{what} holds NaN or inf weights ({', '.join(bad[:3])}"
            f"{' ...' if len(bad) > 3 else ''}): it is damaged or came from a diverged run"
        )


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


def _check_config(cfg: FSFNetConfig) -> None:
    grid_z = cfg.data.grid[2]
    if cfg.tokenizer.height != grid_z:
        raise InputError(
            f"tokenizer.height ({cfg.tokenizer.height}) must equal the grid's Z {grid_z}"
        )
    if (cfg.predictor.history, cfg.predictor.future) != (cfg.data.history, cfg.data.future):
        raise InputError(
            f"predictor.history/future ({cfg.predictor.history}/{cfg.predictor.future}) must "
            f"equal data.history/future ({cfg.data.history}/{cfg.data.future})"
        )
    if cfg.fusion.heights != grid_z:
        raise InputError(f"fusion.heights ({cfg.fusion.heights}) must equal the grid's Z {grid_z}")
    if cfg.planning.feature_dim != cfg.fusion.channels[0]:
        raise InputError(
            f"planning.feature_dim ({cfg.planning.feature_dim}) must equal "
            f"fusion.channels[0] ({cfg.fusion.channels[0]})"
        )
    if cfg.data.future > min(cfg.fusion.horizons, cfg.planning.horizons):
        raise InputError("data.future must not exceed fusion.horizons and planning.horizons")
    if cfg.data.history > cfg.planning.max_history:
        raise InputError("data.history must not exceed planning.max_history")


def _as_numpy(value: Any, name: str) -> np.ndarray:
    if isinstance(value, Tensor):
        return value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        return value
    raise InputError(f"{name} must be a numpy array or a torch tensor, got {type(value).__name__}")


def _as_float64(value: Any, name: str) -> np.ndarray:
    if isinstance(value, Tensor):
        value = value.detach().cpu().numpy()
    try:
        return np.asarray(value, dtype=np.float64)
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
