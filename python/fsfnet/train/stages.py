"""The three training stages of FSF-Net (``train/runner.py`` chains them).

1. ``tokenizer``: the VQ-Mamba tokenizer reconstructs windows of history + future frames (its
   temporal Mamba is causal, so it learns to code frames in the context of their past).
2. ``predictor``: the tokenizer is frozen; the U-Mamba predictor learns the tokenizer's codes
   of the true future from the codes of the history. Codes are cached per window.
3. ``fusion``: tokenizer and predictor are frozen; Quality Fusion learns to fuse the BEV-flow
   forecast (deterministic, cached per window) with the VQ-Mamba forecast probabilities, and
   the planning head learns the future ego trajectory (L2) from the fused features.

Each stage starts from the best checkpoint of the one before (``OUT/<stage>/best.pt``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import Dataset
from tqdm import tqdm

from fsfnet.data.loader import collate
from fsfnet.ego_motion import past_ego_motion
from fsfnet.metrics import OccupancyMetrics
from fsfnet.models.fusion import window_reconstruction
from fsfnet.models.row_ops import argmax_along
from fsfnet.train.low_trust import WindowKey, low_trust_world
from fsfnet.train.trainer import Stage

if TYPE_CHECKING:
    from fsfnet.config import FSFNetConfig
    from fsfnet.models.fsfnet import FSFNet
    from fsfnet.models.predictor import Predictor
    from fsfnet.models.tokenizer import Tokenizer

M = TypeVar("M", bound=nn.Module)
# A planning head replaces the kept one only if its validation L2 is this share lower: a
# validation of a few windows cannot tell 0.2 % from noise (measured: a head kept for 0.2 %
# was 0.1 m worse than its constant-acceleration start on the test scenes).
PLANNING_KEEP_MARGIN = 0.02
# ... and only if it beats the extrapolation it corrects (its untrained self) window by
# window: the mean gain in L2 at least this many standard errors above zero, the error taken
# over blocks of history + future consecutive windows (windows one frame apart share all but
# a frame; blocks of them far less), so that one stretch of road does not count many times.
# Measured: a head 12.6 % better than constant acceleration on the demo's six validation
# windows was worse on the whole validation scene (0.990 against 0.968 m) and on the test
# scenes (0.954 against 0.841 m, better in 9 of 46 windows).
PLANNING_SIGNIFICANCE = 2.0
T = TypeVar("T")


# -- the modules DistributedDataParallel wraps: forward(**inputs) -> (output, losses) ------


class TokenizerStep(nn.Module):
    def __init__(self, tokenizer: nn.Module) -> None:
        super().__init__()
        self.tokenizer = tokenizer

    def forward(self, frames: torch.Tensor) -> tuple[Any, dict[str, torch.Tensor]]:
        return self.tokenizer(frames)


class PredictorStep(nn.Module):
    """The predictor on its code loss, plus ``predictor.voxel_loss`` x the voxel loss through
    the frozen tokenizer's decoder when that weight is set."""

    def __init__(self, predictor: Predictor, tokenizer: Tokenizer) -> None:
        super().__init__()
        self.predictor = predictor
        self.decoder_of = [tokenizer]  # in a list: not a submodule, so not wrapped or saved

    def forward(
        self,
        history_codes: torch.Tensor,
        future_codes: torch.Tensor,
        covered: torch.Tensor | None = None,
        future: torch.Tensor | None = None,
    ) -> tuple[Any, dict[str, torch.Tensor]]:
        from fsfnet.models.predictor import decoded_loss

        logits, losses = self.predictor(history_codes, future_codes, covered)
        cfg = self.predictor.cfg
        if cfg.voxel_loss > 0 and future is not None:
            voxel = decoded_loss(self.decoder_of[0], logits, future, cfg.voxel_crop)
            losses = {**losses, "voxel_ce": voxel.detach()}
            losses["loss"] = losses["loss"] + cfg.voxel_loss * voxel
        return logits, losses


class FusionStep(nn.Module):
    """Quality Fusion plus the planning head, trained together on the sum of their losses."""

    def __init__(
        self,
        fusion: nn.Module,
        planning: nn.Module,
        planning_weight: float = 1.0,
        planning_detach: bool = True,
    ) -> None:
        super().__init__()
        self.fusion = fusion
        self.planning = planning
        self.planning_weight = planning_weight
        self.planning_detach = planning_detach

    def forward(
        self,
        bev_labels: torch.Tensor,
        vq_probs: torch.Tensor,
        target: torch.Tensor,
        history_traj: torch.Tensor,
        target_traj: torch.Tensor,
        quality: torch.Tensor | None = None,
        band_fill: torch.Tensor | None = None,
    ) -> tuple[tuple[Any, torch.Tensor], dict[str, torch.Tensor]]:
        fused, fusion_losses = self.fusion(
            bev_labels, vq_probs, target, quality=quality, band_fill=band_fill
        )
        features = fused.features.detach() if self.planning_detach else fused.features
        traj, planning_losses = self.planning(features, history_traj, target_traj)
        losses = {f"fusion_{k}": v for k, v in fusion_losses.items() if k != "loss"}
        losses.update({f"planning_{k}": v for k, v in planning_losses.items() if k != "loss"})
        losses["fusion_loss"] = fusion_losses["loss"]
        losses["planning_loss"] = planning_losses["loss"]
        losses["loss"] = fusion_losses["loss"] + self.planning_weight * planning_losses["loss"]
        return (fused, traj), losses


# -- helpers --------------------------------------------------------------------------------


def _labels(batch: dict[str, Any], key: str, device: torch.device) -> torch.Tensor:
    """uint8 label volumes of the batch as int64 on ``device``."""
    return torch.as_tensor(batch[key]).to(device=device, dtype=torch.long)


def _past_motion(
    batch: dict[str, Any], cfg: FSFNetConfig, rows: list[int] | None = None
) -> np.ndarray | None:
    """The past relative ego motions (B, H - 1, 4, 4) of the batch (of its ``rows``) for a
    model with ``data.past_poses``, else None (the model estimates them from the frames)."""
    if not cfg.data.past_poses:
        return None
    past = past_ego_motion(batch, cfg.data.history)
    return past if rows is None else past[rows]


def _keys(batch: dict[str, Any]) -> list[WindowKey]:
    starts = batch["start"]
    starts = starts.tolist() if isinstance(starts, torch.Tensor) else list(starts)
    return [(str(s), int(t)) for s, t in zip(batch["scene"], starts, strict=True)]


class WindowCache:
    """Per-window results of a frozen part of the model (the BEV-flow forecast, codes, code
    vectors), computed for the windows of a batch not seen before and kept on the CPU."""

    def __init__(self) -> None:
        self._items: dict[WindowKey, Any] = {}

    def get(
        self,
        batch: dict[str, Any],
        compute: Callable[[list[int]], Sequence[T]],
        rows: Sequence[int] | None = None,
    ) -> list[T]:
        """The entries of the batch's ``rows`` (default: all), in that order;
        ``compute(missing)`` gives those of the batch rows ``missing``, one per row."""
        keys = _keys(batch)
        wanted = list(range(len(keys))) if rows is None else list(rows)
        missing = [i for i in wanted if keys[i] not in self._items]
        if missing:
            for i, value in zip(missing, compute(missing), strict=True):
                self._items[keys[i]] = value
        return [self._items[keys[i]] for i in wanted]


VQEntry = tuple[torch.Tensor | None, torch.Tensor | None]  # cached code vectors, trust maps


def _freeze(module: M) -> M:
    module.eval()
    module.requires_grad_(False)
    return module


def _scores(metrics: OccupancyMetrics, prefix: str = "") -> dict[str, float]:
    """Mean IoU / mIoU over the horizons plus the per-horizon mIoU, keyed with ``prefix``."""
    report = metrics.compute()
    out = {
        f"{prefix}iou": float(np.mean([h.iou for h in report.horizons])),
        f"{prefix}miou": float(np.mean([h.miou for h in report.horizons])),
    }
    if len(report.horizons) > 1:
        out.update({f"{prefix}miou_{h.horizon}": h.miou for h in report.horizons})
    return out


def _argmax_labels(logits: torch.Tensor) -> torch.Tensor:
    """``(B, T, C, X, Y, Z)`` logits -> uint8 labels ``(B, T, X, Y, Z)``."""
    return argmax_along(logits, 2).to(torch.uint8)


# -- the stages -----------------------------------------------------------------------------


class TokenizerStage(Stage):
    """Stage 1: reconstruct whole windows (history + future frames) through the codebook."""

    name = "tokenizer"

    def __init__(self, model: FSFNet, device: torch.device) -> None:
        super().__init__(model.cfg.train.tokenizer)
        self.device = device
        self.cfg = model.cfg
        self.vq = model.vq
        self.module = TokenizerStep(model.tokenizer)

    def _frames(self, batch: dict[str, Any], pick: torch.Tensor | None = None) -> torch.Tensor:
        """The sequences the tokenizer codes: history + future frames (B, H + F, X, Y, Z); with
        an ego-aligned predictor, the sequences it reads instead: the history seen from
        future frame ``pick[i]`` (one per window, random unless given) followed by that frame
        (B, H + 1, X, Y, Z)."""
        history = _labels(batch, "history", self.device)
        future = _labels(batch, "future", self.device)
        if not self.vq.predictor.cfg.ego_align:
            return torch.cat([history, future], dim=1)
        frames, _ = self.vq.aligned(history, _past_motion(batch, self.cfg))  # (B, F, H, X, Y, Z)
        if pick is None:
            pick = torch.randint(future.shape[1], (future.shape[0],))
        rows = torch.arange(future.shape[0])
        return torch.cat([frames[rows, pick], future[rows, pick][:, None]], dim=1)

    def inputs(self, batch: dict[str, Any]) -> dict[str, Any]:
        return {"frames": self._frames(batch)}

    def validate(self, module: nn.Module, batches: Iterable[dict[str, Any]]) -> dict[str, float]:
        metrics: OccupancyMetrics | None = None
        losses: list[float] = []
        for batch in batches:
            # validation sees the same future frame of a window every time
            starts = torch.as_tensor(batch["start"]).reshape(-1)
            frames = self._frames(batch, pick=starts % torch.as_tensor(batch["future"]).shape[1])
            logits, loss = module(frames)
            losses.append(float(loss["loss"]))
            if metrics is None:
                metrics = OccupancyMetrics(horizons=1)
            pred = _argmax_labels(logits.float())
            metrics.update(
                pred.flatten(0, 1)[:, None], frames.to(torch.uint8).flatten(0, 1)[:, None]
            )
        if metrics is None:
            return {}
        return {"loss": float(np.mean(losses)), **_scores(metrics)}


class PredictorStage(Stage):
    """Stage 2: future codes from history codes, against the frozen tokenizer's codes."""

    name = "predictor"
    validate_at_start = True  # the untrained predictor copies its input: the bar to beat

    def __init__(self, model: FSFNet, device: torch.device) -> None:
        super().__init__(model.cfg.train.predictor)
        self.device = device
        self.tokenizer: Tokenizer = _freeze(model.tokenizer)
        self.predictor: Predictor = model.predictor
        self.cfg = model.cfg
        self.vq = model.vq
        self.module = PredictorStep(model.predictor, self.tokenizer)
        self._codes = WindowCache()

    def begin(self) -> None:
        """On a fresh start: the code embeddings start from the trained tokenizer codebook."""
        self.vq.sync_embeddings()

    def fast_parameters(self) -> list[nn.Parameter]:
        """The copy bonus."""
        return [self.predictor.copy_logit]

    score_name = "code_accuracy"

    def score(self, metrics: dict[str, float]) -> float | None:
        """The predictor is kept by its own objective, validation code accuracy. (By the mIoU
        of its decoded codes the copy it starts as wins on the demo: a code it learns to
        name right is often a variant of the copy's that decodes no better, and one it
        names wrong costs a rare class more.)"""
        return metrics.get("code_accuracy")

    @torch.no_grad()
    def _window_codes(self, batch: dict[str, Any]) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """``(predictor inputs, future codes)`` of a batch, from ``VQMamba.target_codes``
        (cached per window: the tokenizer is frozen)."""

        def compute(rows: list[int]) -> list[tuple[dict[str, torch.Tensor], torch.Tensor]]:
            history = _labels(batch, "history", self.device)[rows]
            future = _labels(batch, "future", self.device)[rows]
            inputs, targets = self.vq.target_codes(
                history, future, _past_motion(batch, self.cfg, rows)
            )
            return [
                (
                    {name: _compact(value[j]) for name, value in inputs.items()},
                    targets[j].to("cpu", torch.int32),
                )
                for j in range(len(rows))
            ]

        entries = self._codes.get(batch, compute)
        names = entries[0][0].keys()
        inputs = {n: torch.stack([e[0][n] for e in entries]).to(self.device) for n in names}
        inputs = {n: v.long() if n == "history_codes" else v.float() for n, v in inputs.items()}
        future_codes = torch.stack([e[1] for e in entries]).to(self.device).long()
        return inputs, future_codes

    def inputs(self, batch: dict[str, Any]) -> dict[str, Any]:
        inputs, future_codes = self._window_codes(batch)
        future = _labels(batch, "future", self.device)
        return {**inputs, "future_codes": future_codes, "future": future}

    def validate(self, module: nn.Module, batches: Iterable[dict[str, Any]]) -> dict[str, float]:
        metrics: OccupancyMetrics | None = None
        losses: list[float] = []
        accuracy: list[float] = []
        repeat: list[float] = []
        for batch in batches:
            inputs = self.inputs(batch)
            logits, loss = module(**inputs)
            losses.append(float(loss["loss"]))
            accuracy.append(float(loss["accuracy"]))
            repeat.append(float(loss["repeat_accuracy"]))
            decoded = self.tokenizer.decode_latents(self.vq.latents_of(logits))
            pred = _argmax_labels(decoded.float())
            future = torch.as_tensor(batch["future"])
            if metrics is None:
                metrics = OccupancyMetrics(horizons=future.shape[1])
            metrics.update(pred, future.to(self.device))
        if metrics is None:
            return {}
        scores = _scores(metrics)
        return {
            "loss": float(np.mean(losses)),
            "code_accuracy": float(np.mean(accuracy)),
            "repeat_code_accuracy": float(np.mean(repeat)),
            **scores,
        }


def _compact(value: torch.Tensor) -> torch.Tensor:
    """A cached predictor input on the CPU in a small dtype (codes int32, shares float16)."""
    dtype = torch.float16 if value.dtype.is_floating_point else torch.int32
    return value.to("cpu", dtype)


class FusionStage(Stage):
    """Stage 3: Quality Fusion of the BEV-flow and VQ-Mamba forecasts, and the planning head."""

    name = "fusion"
    validate_at_start = True  # the untrained fusion is the BEV-flow forecast: the bar to beat

    def __init__(self, model: FSFNet, device: torch.device) -> None:
        super().__init__(model.cfg.train.fusion)
        self.device = device
        _freeze(model.tokenizer)
        _freeze(model.predictor)
        self.model = model
        self.cfg = model.cfg
        self.fusion = model.fusion
        train = model.cfg.train
        self.module = FusionStep(
            model.fusion, model.planning, train.planning_weight, train.planning_detach
        )
        self._best_planning: tuple[float, dict[str, torch.Tensor]] | None = None
        self._bev = WindowCache()
        self._vq = WindowCache()
        self._bev_low = WindowCache()  # the same from a relabelled history
        self._vq_low = WindowCache()
        self.low_trust_share = train.low_trust_share if model.cfg.fusion.vq_input else 0.0
        self.relabel_world = train.low_trust_relabel == "world"
        self._low_draws = torch.Generator().manual_seed(train.seed + 1)

    def fast_parameters(self) -> list[nn.Parameter]:
        """The fusion's per-voxel tables (gate, class weights, skip scale)."""
        fusion = self.fusion
        tables = [
            fusion.gate_pair,
            fusion.gate_confidence,
            fusion.gate_height,
            fusion.gate_horizon,
            fusion.rank_log_weight,
            fusion.skip_scale,
        ]
        if fusion.gate_quality is not None:
            tables.append(fusion.gate_quality)
        return tables

    def clip_sets(self) -> list[list[nn.Parameter]]:
        """The fusion and the planning head clip their gradient norms apart: at the start
        the planning gradient is 10-100x the fusion's, and one joint norm scaled the fusion's
        steps by 0.01-0.1, swinging from step to step."""
        return [
            [p for p in part.parameters() if p.requires_grad]
            for part in (self.fusion, self.model.planning)
        ]

    def _bev_forecast(
        self, batch: dict[str, Any], history: torch.Tensor, low: list[int]
    ) -> torch.Tensor:
        """``FSFNet.bev_forecast`` of ``history`` (B, F, X, Y, Z), cached per window (the
        ``low`` rows, relabelled, in a cache of their own)."""

        def compute(rows: list[int]) -> list[np.ndarray]:
            frames = history[rows].to("cpu", torch.uint8).numpy()
            past = _past_motion(batch, self.cfg, rows)
            return list(self.model.bev_forecast(np.ascontiguousarray(frames), past_motion=past))

        stacked = np.stack(self._cached(batch, compute, low, self._bev, self._bev_low))
        return torch.from_numpy(stacked).to(self.device).long()

    @torch.no_grad()
    def _vq_probs(
        self, batch: dict[str, Any], history: torch.Tensor, low: list[int]
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``FSFNet.vq_forecast_with_quality`` of ``history``: VQ-Mamba's forecast
        (B, F, 18, X, Y, Z) and the trust maps (B, F, 2, X, Y) or None. What
        ``FSFNet.fusion_latents`` gives is cached per window (the ``low`` rows, relabelled,
        in a cache of their own), so a window seen again only pays for the decoding."""
        entries = self._vq_entries(batch, history, low)
        latents = _stacked([e[0] for e in entries], self.device)
        probs = self.model.fusion_probs(latents, history)
        quality = _stacked([e[1] for e in entries], self.device)
        return probs, None if quality is None else quality.float()

    @torch.no_grad()
    def _vq_entries(
        self, batch: dict[str, Any], history: torch.Tensor, low: list[int]
    ) -> list[VQEntry]:
        """Every row's cached ``FSFNet.fusion_latents`` (latents, trust maps)."""

        def compute(rows: list[int]) -> list[VQEntry]:
            past = _past_motion(batch, self.cfg, rows)
            latents, quality = self.model.fusion_latents(history[rows], past)
            latents = None if latents is None else latents.cpu()
            quality = None if quality is None else quality.to("cpu", torch.float16)
            return [
                (
                    None if latents is None else latents[j],
                    None if quality is None else quality[j],
                )
                for j in range(len(rows))
            ]

        return self._cached(batch, compute, low, self._vq, self._vq_low)

    @torch.no_grad()
    def prepare(self, windows: Dataset[dict[str, Any]]) -> dict[str, Any]:
        """With ``fusion.trust_floor_margin``: the trust floor from the reconstruction of
        every training window (its trust maps, cached for training; each process of a
        distributed run reads its share), set on the fusion and returned as
        ``{"fusion.trust_floor": ...}`` for the checkpoints' config."""
        cfg = self.fusion.cfg
        if cfg.trust_floor_margin is None:
            return {}
        distributed = dist.is_available() and dist.is_initialized()
        rank, world = (dist.get_rank(), dist.get_world_size()) if distributed else (0, 1)
        mine = list(range(rank, len(windows), world))  # type: ignore[arg-type]
        size = self.model.cfg.train.batch_size
        lowest = torch.tensor(float("inf"))
        bar = tqdm(
            range(0, len(mine), size), desc="trust floor", disable=None if rank == 0 else True
        )
        for start in bar:
            batch = collate([windows[i] for i in mine[start : start + size]])
            entries = self._vq_entries(batch, _labels(batch, "history", self.device), [])
            maps = [quality for _, quality in entries if quality is not None]
            if not maps:
                continue
            recon, seen = window_reconstruction(torch.stack(maps).float())
            if bool(seen.any()):
                lowest = torch.minimum(lowest, recon[seen].min())
        if distributed:
            lowest = lowest.to(self.device)
            dist.all_reduce(lowest, op=dist.ReduceOp.MIN)
        if not bool(torch.isfinite(lowest)):
            return {}  # no window the warp saw: keep the configured floor
        cfg.trust_floor = round(max(0.0, float(lowest) - cfg.trust_floor_margin), 4)
        return {"fusion.trust_floor": cfg.trust_floor}

    @staticmethod
    def _cached(
        batch: dict[str, Any],
        compute: Callable[[list[int]], Sequence[T]],
        low: list[int],
        clean_cache: WindowCache,
        low_cache: WindowCache,
    ) -> list[T]:
        """Every row's entry: the ``low`` rows' from ``low_cache``, the others' from
        ``clean_cache``."""
        clean = [i for i in range(len(batch["scene"])) if i not in low]
        entries: dict[int, T] = dict(
            zip(clean, clean_cache.get(batch, compute, clean), strict=True)
        )
        if low:
            entries.update(zip(low, low_cache.get(batch, compute, low), strict=True))
        return [entries[i] for i in range(len(entries))]

    def inputs(self, batch: dict[str, Any]) -> dict[str, Any]:
        return self._inputs(batch, low_trust=True)

    def _inputs(self, batch: dict[str, Any], low_trust: bool) -> dict[str, Any]:
        """The module's inputs; with ``low_trust``, a ``train.low_trust_share`` of the rows
        are low-trust windows (:func:`low_trust_world`): VQ-Mamba reads their disguised history,
        and with ``train.low_trust_relabel="world"`` the BEV flow and the target are of the
        relabelled world too."""
        history = _labels(batch, "history", self.device)
        target = _labels(batch, "future", self.device)
        low: list[int] = []
        if low_trust and self.low_trust_share > 0:
            draws = torch.rand(history.shape[0], generator=self._low_draws)
            low = [i for i, d in enumerate(draws.tolist()) if d < self.low_trust_share]
        swapped = history
        if low:
            keys = _keys(batch)
            worlds = {i: low_trust_world(keys[i]) for i in low}

            def disguised(labels: torch.Tensor) -> torch.Tensor:
                rows = [worlds[i].apply(x) if i in worlds else x for i, x in enumerate(labels)]
                return torch.stack(rows)

            swapped = disguised(history)
            if self.relabel_world:
                target = disguised(target)
        probs, quality = self._vq_probs(batch, swapped, low)
        bev_history = swapped if self.relabel_world else history
        return {
            "bev_labels": self._bev_forecast(batch, bev_history, low if self.relabel_world else []),
            "vq_probs": probs,
            "quality": quality,
            "target": target,
            "history_traj": torch.as_tensor(batch["history_traj"]).to(self.device).float(),
            "target_traj": torch.as_tensor(batch["future_traj"]).to(self.device).float(),
        }

    def validate(self, module: nn.Module, batches: Iterable[dict[str, Any]]) -> dict[str, float]:
        fused_m: OccupancyMetrics | None = None
        bev_m = vq_m = fused_m
        losses: list[float] = []
        l2: list[np.ndarray] = []  # per window: the head's L2, its extrapolation's
        for batch in batches:
            inputs = self._inputs(batch, low_trust=False)
            history = _labels(batch, "history", self.device)
            # the band of a window below the trust floor, as FSFNet.forecast fills it
            inputs["band_fill"] = self.model.untrusted_band_fill(history, inputs["bev_labels"])
            (fused, traj), loss = module(**inputs)
            losses.append(float(loss["loss"]))
            target_traj = inputs["target_traj"]
            start = self.model.planning.extrapolation(inputs["history_traj"], traj.shape[1])
            pair = [(t.float() - target_traj).norm(dim=-1).mean(-1) for t in (traj, start)]
            l2.append(torch.stack(pair, dim=-1).cpu().numpy())  # (B, 2)
            future = inputs["target"].to(torch.uint8)
            if fused_m is None:
                fused_m, bev_m, vq_m = (OccupancyMetrics(horizons=future.shape[1]) for _ in "abc")
            assert bev_m is not None and vq_m is not None
            fused_m.update(_argmax_labels(fused.logits.float()), future)
            bev_m.update(inputs["bev_labels"].to(torch.uint8), future)
            vq_m.update(_argmax_labels(inputs["vq_probs"].float()), future)
        if fused_m is None or bev_m is None or vq_m is None:
            return {}
        windows = np.concatenate(l2)  # (windows, 2)
        trained_l2 = float(windows[:, 0].mean())
        planning_l2 = trained_l2
        if self.cfg.train.planning_keep_best:
            planning_l2 = self._keep_best_planning(windows[:, 0], windows[:, 1])
        return {
            "loss": float(np.mean(losses)),
            "planning_l2": planning_l2,  # of the weights the head holds from here on
            "planning_l2_trained": trained_l2,  # of the weights it was validated with
            "planning_l2_start": float(windows[:, 1].mean()),  # of its extrapolation
            "planning_gain_t": _gain_t(windows[:, 1] - windows[:, 0], self._block()),
            **_scores(fused_m),
            **_scores(bev_m, "bevflow_"),
            **_scores(vq_m, "vq_"),
        }

    def after_validation(self) -> None:
        """In a distributed run, every process takes the planning head the main process
        kept (:meth:`_keep_best_planning` ran there alone)."""
        if self.cfg.train.planning_keep_best and dist.is_available() and dist.is_initialized():
            for tensor in self.model.planning.state_dict().values():
                dist.broadcast(tensor, src=0)

    def resumed(self, metrics: dict[str, float]) -> None:
        """A resumed run's planning head is the one its checkpoint kept, at the validation L2
        the checkpoint records (checkpoints are written right after a validation)."""
        if self.cfg.train.planning_keep_best and "planning_l2" in metrics:
            self._best_planning = (float(metrics["planning_l2"]), self._planning_snapshot())

    def _planning_snapshot(self) -> dict[str, torch.Tensor]:
        """A copy of the planning head's weights."""
        return {k: v.detach().clone() for k, v in self.model.planning.state_dict().items()}

    def _block(self) -> int:
        """Consecutive validation windows per block of :func:`_gain_t`."""
        return self.cfg.data.history + self.cfg.data.future

    def _keep_best_planning(self, head: np.ndarray, start: np.ndarray) -> float:
        """``train.planning_keep_best``: remember the planning head's weights when their
        validation L2 (``head``, per window) is the lowest so far by
        :data:`PLANNING_KEEP_MARGIN` and beats the extrapolation (``start``, per window) by
        :data:`PLANNING_SIGNIFICANCE` standard errors, else put the remembered ones back;
        returns the mean L2 of the weights the head now holds."""
        l2 = float(head.mean())
        if self._best_planning is None:  # the first validation: the weights it starts with
            self._best_planning = (l2, self._planning_snapshot())
            return l2
        lower = l2 < (1 - PLANNING_KEEP_MARGIN) * self._best_planning[0]
        if lower and _gain_t(start - head, self._block()) >= PLANNING_SIGNIFICANCE:
            self._best_planning = (l2, self._planning_snapshot())
            return l2
        self.model.planning.load_state_dict(self._best_planning[1])
        return self._best_planning[0]


def _gain_t(gain: np.ndarray, block: int = 1) -> float:
    """The mean of per-window ``gain`` over its standard error, taken over the means of
    blocks of ``block`` consecutive windows (the last block may be shorter); 0 for fewer than
    two blocks. The error is at least 1e-9 m, so equal gains give a large finite value."""
    means = np.array([gain[i : i + block].mean() for i in range(0, gain.size, max(block, 1))])
    if means.size < 2:
        return 0.0
    error = max(float(means.std(ddof=1)) / float(np.sqrt(means.size)), 1e-9)
    return float(means.mean()) / error


def _stacked(entries: list[torch.Tensor | None], device: torch.device) -> torch.Tensor | None:
    """Cached per-window tensors stacked on ``device``; None where a window cached none."""
    tensors = [e for e in entries if e is not None]
    return torch.stack(tensors).to(device) if len(tensors) == len(entries) else None


STAGE_TYPES: dict[str, type[TokenizerStage | PredictorStage | FusionStage]] = {
    "tokenizer": TokenizerStage,
    "predictor": PredictorStage,
    "fusion": FusionStage,
}
