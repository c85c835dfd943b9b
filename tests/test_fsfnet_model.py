"""FSFNet: checkpoints, batch consistency, ego-motion pass-through, variants, bad input."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from fsfnet import bevflow
from fsfnet.config import DataConfig, FSFNetConfig
from fsfnet.errors import CheckpointError, InputError
from fsfnet.evaluate.methods import ModelMethod
from fsfnet.geometry import homography_from_motion, relative_motion, trajectory_in_frame, yaw_pose
from fsfnet.labels import FREE
from fsfnet.models.fsfnet import FSFNet, estimate_history_traj
from fsfnet.models.fusion import FusionConfig, QualityFusion
from fsfnet.models.planning import PlanningConfig, PlanningHead, constant_velocity

GRID = (16, 16, 16)
HISTORY, FUTURE = 4, 4


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _copy_forecast(history: np.ndarray, steps: int = 4, **_: Any) -> np.ndarray:
    """Test-only stand-in until the Rust forecast lands: the last frame repeated."""
    history = np.asarray(history)
    return np.repeat(history[..., -1:, :, :, :], steps, axis=-4)


def _engine_works() -> bool:
    try:
        bevflow.forecast(np.full((2, 8, 8, 4), FREE, dtype=np.uint8), steps=1)
    except (AttributeError, NotImplementedError):
        return False
    return True


@pytest.fixture(autouse=True)
def _stand_ins(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    if not _engine_works():
        monkeypatch.setattr(bevflow, "forecast", _copy_forecast, raising=False)
    yield


def _config() -> FSFNetConfig:
    # the past-pose ego motion has tests of its own (test_ego_motion.py)
    return FSFNetConfig.preset("tiny").override(
        [f"data.grid={list(GRID)}", "data.past_poses=false"]
    )


def _model(seed: int = 0) -> FSFNet:
    torch.manual_seed(seed)
    model = FSFNet(_config())
    with torch.no_grad():  # open the U-Net and planning paths an untrained model keeps shut
        model.fusion.head.weight.normal_(std=0.5)
        model.planning.out.weight.normal_(std=0.5)
    return model.eval()


def _history(b: int, seed: int = 0) -> np.ndarray:
    """(B, H, X, Y, Z) uint8: a ground layer plus random blocks that drift along x."""
    rng = np.random.default_rng(seed)
    frames = np.full((b, HISTORY, *GRID), FREE, dtype=np.uint8)
    frames[..., 0] = 11
    for i in range(b):
        for _ in range(4):
            x, y, label = rng.integers(0, 12), rng.integers(0, 14), rng.integers(0, 17)
            for t in range(HISTORY):
                frames[i, t, x + t : x + t + 3, y : y + 2, 1:4] = label
    return frames


def _history_traj(b: int) -> np.ndarray:
    speed = np.linspace(1.0, 2.0, b, dtype=np.float32)[:, None]
    x = np.arange(-3, 1, dtype=np.float32)[None] * speed
    return np.stack([x, 0.1 * x], axis=-1)


def test_save_load_gives_identical_outputs(tmp_path: Path) -> None:
    model = _model()
    history, past = _history(2), _history_traj(2)
    labels, traj = model.forecast(history, return_traj=True, history_traj=past)
    path = tmp_path / "model.pt"
    model.save(path, stage="fusion", step=7, epoch=1, metrics={"miou": 12.5})
    loaded = FSFNet.load(path, device="cpu")
    again, traj_again = loaded.forecast(history, return_traj=True, history_traj=past)
    np.testing.assert_array_equal(again, labels)
    np.testing.assert_array_equal(traj_again, traj)
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    checkpoint = torch.load(path, weights_only=True)
    assert checkpoint["format"] == "fsfnet-checkpoint" and checkpoint["version"] == 1
    assert (checkpoint["stage"], checkpoint["step"], checkpoint["epoch"]) == ("fusion", 7, 1)
    assert FSFNetConfig.from_dict(checkpoint["config"]) == model.cfg


def test_batch_forecast_equals_forecast_of_each_sequence() -> None:
    model = _model(1)
    history, past = _history(3, seed=2), _history_traj(3)
    labels, traj = model.forecast(history, return_traj=True, history_traj=past)
    assert labels.shape == (3, FUTURE, *GRID) and labels.dtype == np.uint8
    assert traj.shape == (3, FUTURE, 2) and traj.dtype == np.float32
    for i in range(3):
        one, one_traj = model.forecast(history[i], return_traj=True, history_traj=past[i])
        np.testing.assert_array_equal(one, labels[i])
        np.testing.assert_allclose(one_traj, traj[i], rtol=1e-5, atol=1e-5)
    # Tensor in, tensor out, same labels.
    as_tensor = model.forecast(torch.from_numpy(history))
    assert isinstance(as_tensor, torch.Tensor) and as_tensor.dtype == torch.uint8
    np.testing.assert_array_equal(as_tensor.numpy(), labels)


def test_known_ego_motion_passes_through_to_bev_flow(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[dict[str, Any]] = []
    engine = bevflow.forecast

    def recording(history: np.ndarray, steps: int = 4, **kwargs: Any) -> np.ndarray:
        calls.append({"shape": np.shape(history), "steps": steps, **kwargs})
        return engine(history, steps=steps, **kwargs)

    monkeypatch.setattr(bevflow, "forecast", recording)
    model = _model()
    history = _history(2)
    motion = np.tile(np.eye(4), (2, FUTURE, 1, 1))
    motion[..., 0, 3] = -0.4  # the ego drives 0.4 m forward per frame

    model.forecast(history[0], ego_motion=motion[0])
    assert calls[-1]["steps"] == FUTURE and calls[-1]["shape"] == (1, HISTORY, *GRID)
    np.testing.assert_array_equal(calls[-1]["ego_motion"], motion[:1])

    model.forecast(history, ego_motion=motion, variant="bevflow")
    np.testing.assert_array_equal(calls[-1]["ego_motion"], motion)

    rel = np.tile(np.eye(4), (2, HISTORY + FUTURE - 1, 1, 1))
    rel[:, :, 1, 3] = np.arange(HISTORY + FUTURE - 1)  # tell the steps apart
    batch = {"history": history, "rel_motion": rel, "history_traj": _history_traj(2)}
    ModelMethod(model, "fsfnet", ego_motion=True).predict(batch)
    np.testing.assert_array_equal(calls[-1]["ego_motion"], rel[:, HISTORY - 1 :])
    ModelMethod(model, "fsfnet").predict(batch)
    assert "ego_motion" not in calls[-1]


def test_variants_follow_their_definitions() -> None:
    model = _model(3)
    history = _history(2, seed=4)
    batch = {"history": torch.from_numpy(history), "history_traj": _history_traj(2)}
    bev = model.bev_forecast(history)
    vq = model.vq_forecast(torch.from_numpy(history)).argmax(dim=2).numpy()
    out = {name: ModelMethod(model, name).predict(batch) for name in ("bevflow", "vq-mamba")}
    np.testing.assert_array_equal(out["bevflow"].labels, bev)
    np.testing.assert_array_equal(out["vq-mamba"].labels, vq)
    no_fusion = ModelMethod(model, "no-fusion").predict(batch)
    expected = np.where(bev != FREE, bev, vq)
    np.testing.assert_array_equal(no_fusion.labels, expected)
    assert no_fusion.traj is None and out["bevflow"].traj is None
    full = ModelMethod(model, "fsfnet").predict(batch)
    assert full.labels.shape == (2, FUTURE, *GRID) and full.labels.dtype == np.uint8
    assert full.traj is not None and full.traj.shape == (2, FUTURE, 2)
    labels, traj = model.forecast(history, return_traj=True, history_traj=_history_traj(2))
    np.testing.assert_array_equal(full.labels, labels)
    np.testing.assert_array_equal(full.traj, traj)


def test_bad_input_is_refused() -> None:
    model = _model()
    history = _history(1)
    with pytest.raises(InputError, match="integer"):
        model.forecast(history.astype(np.float32))
    with pytest.raises(InputError, match="history"):
        model.forecast(history[0, 0])
    with pytest.raises(InputError, match="4 frames"):
        model.forecast(history[:, :3])
    with pytest.raises(InputError, match="the batch is empty"):
        model.forecast(history[:0])
    with pytest.raises(InputError, match="grid"):
        model.forecast(history[..., :8])
    with pytest.raises(InputError, match=r"0\.\.17"):
        model.forecast(np.where(history == FREE, 18, history))
    with pytest.raises(InputError, match=r"0\.\.17"):
        model.forecast(history.astype(np.int16) - 1)
    with pytest.raises(InputError, match="numpy"):
        model.forecast(history.tolist())
    with pytest.raises(InputError, match="variant"):
        model.forecast(history, variant="magic")
    with pytest.raises(InputError, match="variant"):
        ModelMethod(model, "magic")
    with pytest.raises(InputError, match="return_traj"):
        model.forecast(history, return_traj=True, variant="vq-mamba")
    # sizes that follow from others are not fields: they cannot disagree
    with pytest.raises(InputError, match=r"planning\.feature_dim is not a field"):
        _config().override(["planning.feature_dim=7"])
    with pytest.raises(InputError, match=r"fusion\.heights is not a field"):
        _config().override(["fusion.heights=8"])
    changed = _config()
    changed.data.future = 9  # assigned after the config was made: checked where it is used
    with pytest.raises(InputError, match=r"data\.future must not exceed"):
        FSFNet(changed)


def test_wrong_checkpoints_raise_checkpoint_error(tmp_path: Path) -> None:
    model = _model()
    with pytest.raises(CheckpointError, match="does not exist"):
        FSFNet.load(tmp_path / "missing.pt")
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot read"):
        FSFNet.load(text)
    other = tmp_path / "other.pt"
    torch.save({"weights": {}}, other)
    with pytest.raises(CheckpointError, match="not an fsfnet checkpoint"):
        FSFNet.load(other)
    good = model.checkpoint()
    cases = {
        "version": {**good, "version": 99},
        "config": {**good, "config": {**good["config"], "fusion": {"nonsense": 1}}},
        "weights": {**good, "model": {k: v for k, v in good["model"].items() if "head" not in k}},
    }
    cases["model"] = {**good, "model": None}
    for name, checkpoint in cases.items():
        path = tmp_path / f"{name}.pt"
        torch.save(checkpoint, path)
        with pytest.raises(CheckpointError, match=name if name != "weights" else "match"):
            FSFNet.load(path)


def test_paper_fusion_and_planning_on_a_full_grid() -> None:
    # One forward at the paper's sizes (one future frame) on the CPU: shapes and the start
    # from the gated coarse fusion and the constant-velocity trajectory.
    torch.manual_seed(0)
    fusion = QualityFusion(FusionConfig.paper(), heights=16)
    planning = PlanningHead(PlanningConfig.paper(), feature_dim=32)
    gen = torch.Generator().manual_seed(0)
    bev = torch.randint(0, 18, (1, 1, 200, 200, 16), generator=gen)
    probs = torch.softmax(torch.randn(1, 1, 18, 200, 200, 16, generator=gen), dim=2)
    past = torch.from_numpy(_history_traj(1))
    with torch.no_grad():
        out, _ = fusion(bev, probs)
        traj, _ = planning(out.features, past)
    assert out.logits.shape == (1, 1, 18, 200, 200, 16)
    assert out.features.shape == (1, 1, 32, 200, 200)
    assert bool(torch.isfinite(out.features).all())
    agree = bev == probs.argmax(dim=2)
    assert bool((out.logits.argmax(dim=2)[agree] == bev[agree]).all())
    assert torch.allclose(traj, constant_velocity(past, 1))


def test_history_traj_is_chained_from_the_frame_homographies(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The engine is replaced by the exact homographies of known ego poses, so this checks
    # the chaining: the past ego origins must land where the poses put them.
    poses = np.stack([yaw_pose(2.0 * t, 0.3 * t * t, 0.1 * t) for t in range(HISTORY)])
    homographies = [
        homography_from_motion(relative_motion(poses[t - 1], poses[t]), GRID)
        for t in range(HISTORY)
    ]

    def heights(volume: np.ndarray) -> np.ndarray:  # frame t -> a map filled with t
        return np.broadcast_to(np.arange(len(volume))[:, None, None], volume.shape[:3])

    def estimate(h0: np.ndarray, h1: np.ndarray) -> tuple[np.ndarray, float]:
        assert int(h1[0, 0]) == int(h0[0, 0]) + 1
        return homographies[int(h1[0, 0])], 1.0

    monkeypatch.setattr(bevflow, "height_map", heights)
    monkeypatch.setattr(bevflow, "estimate_homography", estimate)
    traj = estimate_history_traj(_history(2))
    expected = trajectory_in_frame(poses, HISTORY - 1)
    assert traj.shape == (2, HISTORY, 2) and traj.dtype == np.float32
    np.testing.assert_allclose(traj[0], expected, atol=1e-4)
    np.testing.assert_allclose(traj[1], expected, atol=1e-4)
    # forecast() uses it when no history_traj is given.
    model = _model()
    _, from_frames = model.forecast(_history(1)[0], return_traj=True)
    _, given = model.forecast(_history(1)[0], return_traj=True, history_traj=expected)
    np.testing.assert_allclose(from_frames, given, atol=1e-4)


@pytest.mark.skipif(not _engine_works(), reason="the Rust BEV-flow engine is not built")
def test_history_traj_from_the_engine_follows_a_known_drive() -> None:
    # A static world seen by an ego that drives 2 cells (0.8 m) forward per frame.
    rng = np.random.default_rng(0)
    size = 64
    world = np.full((size + 20, size + 20, 16), FREE, dtype=np.uint8)
    world[..., 0] = 11
    for _ in range(60):
        a, b = rng.integers(0, size + 16, 2)
        dx, dy, top = rng.integers(2, 5), rng.integers(2, 5), rng.integers(2, 10)
        world[a : a + dx, b : b + dy, 1:top] = rng.integers(0, 17)
    frames = np.stack([world[2 * t : 2 * t + size, 5 : 5 + size] for t in range(HISTORY)])
    traj = estimate_history_traj(frames[None])[0]
    expected = np.stack([0.8 * np.arange(-3, 1), np.zeros(HISTORY)], axis=-1)
    np.testing.assert_allclose(traj, expected, atol=0.05)


def test_bad_device_names_raise_input_errors() -> None:
    from fsfnet.models.fsfnet import _default_device

    with pytest.raises(InputError, match="device"):
        _default_device("bogus")
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="CUDA"):
            _default_device("cuda")


def test_a_config_written_before_the_learning_options_reads_as_what_it_was() -> None:
    from fsfnet.config import FSFNetConfig

    data = FSFNetConfig.preset("tiny").to_dict()
    for part, keys in {
        "tokenizer": ("local_codes",),
        "predictor": ("ego_align", "voxel_loss", "voxel_crop", "decode"),
        "fusion": ("vq_input",),
        "planning": ("extrapolation", "correction_speed"),
    }.items():
        for key in keys:
            del data[part][key]
    del data["train"]["predictor"]["fast_lr_scale"]
    old = FSFNetConfig.from_dict(data)
    assert (old.predictor.ego_align, old.predictor.voxel_loss, old.predictor.decode) == (
        False,
        0.0,
        "argmax",
    )
    assert not old.tokenizer.local_codes  # the conv encoder its weights were trained as
    assert old.fusion.vq_input and old.planning.extrapolation == "constant-velocity"
    assert old.planning.correction_speed == 0.0
    assert old.train.predictor.fast_lr_scale == 1.0
    # the presets use the new forms
    tiny = FSFNetConfig.preset("tiny")
    assert tiny.predictor.ego_align and tiny.planning.extrapolation == "constant-acceleration"
    assert tiny.tokenizer.local_codes and not FSFNetConfig.preset("paper").tokenizer.local_codes
    assert not FSFNetConfig.preset("paper").predictor.ego_align  # the paper's predictor


def test_a_grid_of_eight_heights_reaches_every_part() -> None:
    # the grid's Z is handed to the tokenizer, the fusion (and so the whole forecast)
    cfg = dataclasses.replace(
        FSFNetConfig.preset("tiny"), data=DataConfig(history=HISTORY, future=2, grid=(16, 16, 8))
    )
    model = FSFNet(cfg).eval()
    assert model.tokenizer.height == 8 and model.fusion.heights == 8
    history = np.random.default_rng(0).integers(0, 18, (HISTORY, 16, 16, 8), dtype=np.uint8)
    labels, traj = model.forecast(history, return_traj=True)
    assert labels.shape == (2, 16, 16, 8) and traj.shape == (2, 2)
    assert model.vq_forecast(torch.from_numpy(history)[None]).shape == (1, 2, 18, 16, 16, 8)
