"""Occ3D-nuScenes reader: scenes from OccWorld's info pickles, frames from ``labels.npz``.

Layout (docs/contracts.md "Occ3D-nuScenes on disk")::

    ROOT/gts/{scene}/{token}/labels.npz          semantics, mask_lidar, mask_camera
    ROOT/nuscenes_infos_{split}_temporal_v3_scene.pkl   (or one level up, or named)

The pickle holds ``data['infos'][scene]``: a time-ordered list of frame dicts with ``token``,
``ego2global_translation``, ``ego2global_rotation`` (w, x, y, z), ``gt_ego_fut_trajs`` and
``pose_mode``. Every start index of every scene is a sample (sliding windows).
"""

from __future__ import annotations

import itertools
import pickle
import warnings
import zipfile
from collections import Counter, OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fsfnet.errors import DataError, FsfnetError, InputError
from fsfnet.geometry import pose_matrix, relative_motions, trajectory_in_frame
from fsfnet.labels import FREE, GRID_SHAPE

# (history, future) of the two evaluation protocols (docs/contracts.md "Evaluation protocols").
PROTOCOLS: dict[str, tuple[int, int]] = {"paper": (4, 4), "occworld": (5, 6)}
NPZ_KEYS = ("semantics", "mask_lidar", "mask_camera")
REQUIRED_FRAME_KEYS = ("token", "ego2global_translation", "ego2global_rotation")


def info_file_name(split: str) -> str:
    """File name of OccWorld's info pickle for a split (``train`` or ``val``)."""
    return f"nuscenes_infos_{split}_temporal_v3_scene.pkl"


def find_info_file(root: Path, split: str) -> Path:
    """The info pickle of ``split`` beside ``root/gts`` or one level up (OccWorld's layout)."""
    candidates = [root / info_file_name(split), root.parent / info_file_name(split)]
    for path in candidates:
        if path.is_file():
            return path
    tried = ", ".join(str(p) for p in candidates)
    raise DataError(
        f"info pickle for split {split!r} not found (tried {tried}); name it with info_file"
    )


@dataclass(frozen=True)
class Frame:
    """One key frame of a scene: where its labels are and the ego pose (4x4 ego-to-global)."""

    token: str
    path: Path
    pose: np.ndarray


@dataclass(frozen=True)
class Scene:
    name: str
    frames: tuple[Frame, ...]


def read_scenes(info_file: Path, gts_dir: Path) -> list[Scene]:
    """Parse an info pickle into scenes; raises :class:`DataError` naming the file."""
    try:
        with open(info_file, "rb") as handle:
            data = pickle.load(handle)
    except FileNotFoundError as err:
        raise DataError(f"info pickle {info_file} does not exist") from err
    except FsfnetError:
        raise
    except Exception as err:  # a pickle of garbage can raise nearly anything
        raise DataError(f"cannot read info pickle {info_file}: {err}") from err
    infos = data.get("infos") if isinstance(data, dict) else None
    if not isinstance(infos, dict):
        raise DataError(f"{info_file}: expected a dict with 'infos' mapping scene -> frame list")
    scenes = []
    for name, frames in infos.items():
        if not isinstance(frames, list | tuple):
            raise DataError(f"{info_file}: infos[{name!r}] must be a list of frame dicts")
        _check_frame_order(frames, info_file, str(name))
        scenes.append(
            Scene(str(name), tuple(_parse_frame(f, info_file, name, gts_dir) for f in frames))
        )
    return scenes


def _check_frame_order(frames: list | tuple, info_file: Path, scene: str) -> None:
    """A scene's frames must be in time order and each frame listed once: windows are cut
    from the list as it is, so reversed or repeated frames would train and score nonsense."""
    tokens = [f.get("token") for f in frames if isinstance(f, dict)]
    repeated = sorted(str(t) for t, n in Counter(map(str, tokens)).items() if n > 1)
    if repeated:
        raise DataError(f"{info_file}: scene {scene!r} lists frame {repeated[0]!r} more than once")
    stamps = [f.get("timestamp") for f in frames if isinstance(f, dict)]
    times = [t for t in stamps if isinstance(t, int | float)]
    if len(times) != len(frames):
        return  # no timestamps (optional in the layout): the list order is the time order
    for t, (before, after) in enumerate(itertools.pairwise(times)):
        if not after > before:
            raise DataError(
                f"{info_file}: scene {scene!r} is not in time order: frame {t + 1} has "
                f"timestamp {after}, not after frame {t}'s {before} (frames must be listed "
                "oldest first, each once)"
            )


def _parse_frame(frame: Any, info_file: Path, scene: str, gts_dir: Path) -> Frame:
    if not isinstance(frame, dict) or any(key not in frame for key in REQUIRED_FRAME_KEYS):
        raise DataError(
            f"{info_file}: a frame of scene {scene!r} lacks one of {REQUIRED_FRAME_KEYS}"
        )
    token = str(frame["token"])
    try:
        pose = pose_matrix(frame["ego2global_translation"], frame["ego2global_rotation"])
    except Exception as err:  # InputError, or numpy failing on a non-numeric value
        raise DataError(
            f"{info_file}: bad ego pose in scene {scene!r}, frame {token!r}: {err}"
        ) from err
    return Frame(token, gts_dir / scene / token / "labels.npz", pose)


def load_labels(path: Path, grid: tuple[int, int, int], keys: tuple[str, ...] = NPZ_KEYS) -> dict:
    """Read ``keys`` of one ``labels.npz``; semantics as uint8, masks as bool.

    Raises :class:`DataError` naming the file when it is missing or unreadable, a key is
    absent, a shape differs from ``grid`` or a label exceeds 17.
    """
    if path.is_dir():
        raise DataError(f"labels file {path} is a folder, not a labels.npz")
    try:
        with open(path, "rb") as handle:
            if handle.read(4) != b"PK\x03\x04":  # every .npz is a zip archive
                raise DataError(f"{path} is not an .npz archive (no zip header)")
            handle.seek(0)
            with np.load(handle) as npz:
                missing = [key for key in keys if key not in npz.files]
                if missing:
                    raise DataError(f"{path}: missing key(s) {missing} (has {npz.files})")
                arrays = {key: npz[key] for key in keys}
    except FileNotFoundError as err:
        raise DataError(f"labels file {path} does not exist") from err
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        if isinstance(err, DataError):
            raise
        raise DataError(f"cannot read labels file {path}: {err}") from err
    out = {}
    for key, array in arrays.items():
        if array.shape != tuple(grid):
            raise DataError(
                f"{path}: {key} has shape {array.shape}, expected {tuple(grid)}; give the "
                "dataset's grid (--grid X Y Z, or --set data.grid=[X,Y,Z] for fsfnet train)"
            )
        if not (np.issubdtype(array.dtype, np.integer) or array.dtype == np.bool_):
            raise DataError(f"{path}: {key} has dtype {array.dtype}, expected an integer type")
        if key == "semantics":
            if array.size and (int(array.max()) > FREE or int(array.min()) < 0):
                raise DataError(f"{path}: semantics has labels outside 0..{FREE}")
            out[key] = array.astype(np.uint8, copy=False)
        else:
            out[key] = array.astype(bool, copy=False)
    return out


class OccWindows:
    """Sliding windows of ``history`` + ``future`` frames over every scene of a split.

    ``root`` holds ``gts/`` and (unless ``info_file`` names it) the info pickle; ``grid`` is
    the expected frame shape. Scenes shorter than a window are skipped with a warning. Frames
    load lazily; the last ``cache_size`` files stay in memory (windows overlap).
    ``OccWindows(...)[i]`` returns the sample dict of docs/internals.md.
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        history: int = 4,
        future: int = 4,
        *,
        info_file: str | Path | None = None,
        grid: tuple[int, int, int] = GRID_SHAPE,
        cache_size: int = 24,
        check_files: bool = True,
    ) -> None:
        if history < 1 or future < 0:
            raise InputError(f"history must be >= 1 and future >= 0, got {history}, {future}")
        if len(grid) != 3 or min(grid) < 1:
            raise InputError(f"grid must be three positive sizes (X, Y, Z), got {grid}")
        self.root = Path(root)
        self.split = split
        self.history, self.future = int(history), int(future)
        self.grid = tuple(int(g) for g in grid)
        gts_dir = self.root / "gts"
        if not gts_dir.is_dir():
            raise DataError(f"labels folder {gts_dir} does not exist (expected ROOT/gts/)")
        self.info_file = Path(info_file) if info_file else find_info_file(self.root, split)
        length = self.history + self.future
        all_scenes = read_scenes(self.info_file, gts_dir)
        if not all_scenes:
            raise DataError(f"split {split!r} in {self.info_file} has no scenes")
        self.scenes = [s for s in all_scenes if len(s.frames) >= length]
        short = [s.name for s in all_scenes if len(s.frames) < length]
        if short:
            warnings.warn(
                f"{self.info_file}: skipped {len(short)} scene(s) shorter than {length} frames: "
                + ", ".join(short[:10])
                + (" ..." if len(short) > 10 else ""),
                stacklevel=2,
            )
        if not self.scenes:
            raise DataError(f"{self.info_file}: no scene has the {length} frames a window needs")
        if check_files:
            for scene in self.scenes:
                for frame in scene.frames:
                    if not frame.path.is_file():
                        raise DataError(f"labels file {frame.path} does not exist")
        # index -> (scene index, start frame)
        self._index = [
            (s, start)
            for s, scene in enumerate(self.scenes)
            for start in range(len(scene.frames) - length + 1)
        ]
        self.cache_size = cache_size
        self._cache: OrderedDict[tuple[Path, str], np.ndarray] = OrderedDict()

    @classmethod
    def with_protocol(
        cls, root: str | Path, split: str, protocol: str, **kwargs: Any
    ) -> OccWindows:
        """Windows of a named protocol: ``"paper"`` (4 + 4) or ``"occworld"`` (5 + 6)."""
        if protocol not in PROTOCOLS:
            raise InputError(f"protocol must be one of {tuple(PROTOCOLS)}, got {protocol!r}")
        history, future = PROTOCOLS[protocol]
        return cls(root, split, history, future, **kwargs)

    def __len__(self) -> int:
        return len(self._index)

    def _array(self, path: Path, key: str) -> np.ndarray:
        cached = self._cache.get((path, key))
        if cached is not None:
            self._cache.move_to_end((path, key))
            return cached
        array = load_labels(path, self.grid, (key,))[key]  # type: ignore[arg-type]
        self._cache[(path, key)] = array
        while len(self._cache) > self.cache_size * 3:
            self._cache.popitem(last=False)
        return array

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"window index {index} out of range for {len(self)} windows")
        scene_index, start = self._index[index]
        scene = self.scenes[scene_index]
        frames = scene.frames[start : start + self.history + self.future]
        past, coming = frames[: self.history], frames[self.history :]
        poses = np.stack([f.pose for f in frames])  # (H + F, 4, 4)
        traj = trajectory_in_frame(poses, self.history - 1)  # (H + F, 2)
        traj[self.history - 1] = 0.0  # exactly, not inv(E) @ E rounding

        def stack(chosen: tuple[Frame, ...], key: str, dtype: type) -> np.ndarray:
            if not chosen:
                return np.zeros((0, *self.grid), dtype=dtype)
            return np.stack([self._array(f.path, key) for f in chosen])

        return {
            "history": stack(past, "semantics", np.uint8),
            "future": stack(coming, "semantics", np.uint8),
            "mask_camera": stack(coming, "mask_camera", np.bool_),
            "mask_lidar": stack(coming, "mask_lidar", np.bool_),
            "ego_poses": poses,
            "rel_motion": relative_motions(poses),
            "history_traj": traj[: self.history],
            "future_traj": traj[self.history :],
            "scene": scene.name,
            "start": start,
        }

    def __repr__(self) -> str:
        return (
            f"OccWindows({str(self.root)!r}, split={self.split!r}, history={self.history}, "
            f"future={self.future}, scenes={len(self.scenes)}, windows={len(self)})"
        )
