"""Occ3D-nuScenes label set, grid geometry and the paper's colour palette."""

from __future__ import annotations

CLASS_NAMES: tuple[str, ...] = (
    "others",
    "barrier",
    "bicycle",
    "bus",
    "car",
    "construction_vehicle",
    "motorcycle",
    "pedestrian",
    "traffic_cone",
    "trailer",
    "truck",
    "driveable_surface",
    "other_flat",
    "sidewalk",
    "terrain",
    "manmade",
    "vegetation",
    "free",
)
FREE = 17
NUM_LABELS = 18  # 17 semantic classes + free
NUM_SEMANTIC = 17

# Movable classes (agents) and the obstacles an ego vehicle must not hit.
MOVABLE_CLASSES: tuple[int, ...] = (2, 3, 4, 5, 6, 7, 9, 10)
OBSTACLE_CLASSES: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 15, 16)

# Share of each semantic class 0..16 among the occupied voxels of real Occ3D-nuScenes
# (percent), and the share of free voxels (docs/contracts.md, "Class shares").
OCC3D_OCCUPIED_PERCENT: tuple[float, ...] = (
    *(0.17, 0.35, 0.03, 0.4, 3.1, 0.13, 0.03, 0.4, 0.08, 0.4, 1.1),  # objects
    *(32.0, 0.8, 9.4, 11.2, 19.3, 21.2),  # surfaces, manmade, vegetation
)
OCC3D_OCCUPIED_FRACTION = 0.225
OCC3D_FREE_FRACTION = 0.775

# Grid: voxel 0.4 m, x and y in [-40, 40) m, z in [-1, 5.4) m.
GRID_SHAPE: tuple[int, int, int] = (200, 200, 16)
VOXEL_SIZE = 0.4
RANGE_MIN: tuple[float, float, float] = (-40.0, -40.0, -1.0)
FRAME_INTERVAL_S = 0.5  # 2 Hz keyframes

# The paper's palette (\definecolor lines of FSF-Net.tex); "others" and free are ours.
PALETTE: dict[int, tuple[int, int, int]] = {
    0: (0, 0, 0),
    1: (255, 120, 50),
    2: (255, 192, 203),
    3: (255, 255, 0),
    4: (0, 150, 245),
    5: (0, 255, 255),
    6: (200, 180, 0),
    7: (255, 0, 0),
    8: (255, 240, 150),
    9: (135, 60, 0),
    10: (160, 32, 240),
    11: (255, 0, 255),
    12: (139, 137, 137),
    13: (75, 0, 75),
    14: (150, 240, 80),
    15: (213, 213, 213),
    16: (0, 175, 0),
    17: (255, 255, 255),
}
