"""The static town: a network of curved roads, and its rendering into a world voxel map.

Roads are smooth curves (``y = f(x)`` for east-west roads, ``x = f(y)`` for north-south
ones) that cross at intersections. ``render_town`` rasterises the part of the town the ego
will see into a ``WorldMap``: a ``(NX, NY, ZW)`` label volume whose heights are relative to
the local ground (ground top at index ``GROUND_K``), plus a ground elevation map and the
small props (cones, clutter) that are drawn per frame so that they can flicker.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from fsfnet.data.synth.paths import Path
from fsfnet.labels import FREE, VOXEL_SIZE

LANE_WIDTH = 3.5
GROUND_K = 2  # voxel index of the ground layer (z in [-0.2, 0.2) m)
EXTRA_Z = 4  # world voxels above the grid top, seen when the ego pitches

# label ids (fsfnet.labels.CLASS_NAMES)
OTHERS, BARRIER, CONE = 0, 1, 8
CONSTRUCTION = 5
DRIVEABLE, OTHER_FLAT, SIDEWALK, TERRAIN, MANMADE, VEGETATION = 11, 12, 13, 14, 15, 16


@dataclass(frozen=True)
class Road:
    """A road whose centreline is ``across = base + amp * sin(2 pi u / wavelength + phase)``.

    ``u`` is x for an east-west road (``horizontal``) and y otherwise; ``across`` the other
    coordinate. Travel is on the right; ``lanes`` per direction.
    """

    horizontal: bool
    base: float
    amp: float
    wavelength: float
    phase: float
    lanes: int
    parking: float  # width of the parking strip on each side, 0 for none
    sidewalk: float  # width of each sidewalk, 0 for a terrain shoulder
    median: float  # width of the central island (other_flat), 0 for none

    @property
    def halfwidth(self) -> float:
        return self.median / 2 + self.lanes * LANE_WIDTH + self.parking

    def across(self, u: np.ndarray | float) -> np.ndarray:
        return self.base + self.amp * np.sin(2 * np.pi * u / self.wavelength + self.phase)

    def slope(self, u: np.ndarray | float) -> np.ndarray:
        k = 2 * np.pi / self.wavelength
        return self.amp * k * np.cos(k * u + self.phase)

    def point(self, u: np.ndarray | float) -> np.ndarray:
        u = np.asarray(u, dtype=np.float64)
        v = self.across(u)
        return np.stack([u, v] if self.horizontal else [v, u], axis=-1)

    def centreline(self, u0: float, u1: float, step: float = 0.5) -> Path:
        """Centreline from ``u0`` to ``u1`` (either order: the path runs from u0 to u1)."""
        count = max(2, int(abs(u1 - u0) / step) + 1)
        return Path(self.point(np.linspace(u0, u1, count)))

    def lane(self, u0: float, u1: float, offset: float) -> Path:
        """Path from ``u0`` to ``u1`` at ``offset`` metres right of the centre (travel side)."""
        return self.centreline(u0, u1).offset(-offset)

    def lane_offset(self, index: int) -> float:
        return self.median / 2 + (index + 0.5) * LANE_WIDTH

    def distance(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """Approximate distance (NX, NY) of grid points to the centreline."""
        u, v = (xs[:, None], ys[None, :]) if self.horizontal else (ys[None, :], xs[:, None])
        return np.abs(v - self.across(u)) / np.sqrt(1 + self.slope(u) ** 2)


@dataclass
class Town:
    roads: list[Road]

    def crossing(self, a: Road, b: Road) -> tuple[float, float]:
        """Parameters ``(u_a, u_b)`` where roads of different orientation cross."""
        u_b = np.asarray(a.base)  # b's parameter runs along a's `across` axis
        u_a = np.asarray(b.base)
        for _ in range(30):
            u_a = b.across(u_b)
            u_b = a.across(u_a)
        return float(u_a), float(u_b)

    def crossings(self, road: Road) -> list[tuple[float, Road, float]]:
        """Every crossing of ``road``: ``(u on road, other road, u on other)``, sorted by u."""
        found = [
            (*self.crossing(road, other), other)
            for other in self.roads
            if other.horizontal != road.horizontal
        ]
        return sorted((u, other, v) for u, v, other in found)


def make_town(rng: np.random.Generator, extent: float) -> Town:
    """Roads covering ``[-extent, extent]^2``: a warped grid with varied blocks and roads."""
    roads = []
    for horizontal in (True, False):
        position = -extent - rng.uniform(20, 80)
        first = True
        while position < extent + 80:
            lanes = int(rng.choice([1, 1, 1, 2]))
            wide = lanes == 2
            roads.append(
                Road(
                    horizontal=horizontal,
                    base=0.0 if first and horizontal else position,
                    amp=float(rng.uniform(0, 14) if rng.random() < 0.7 else 0.0),
                    wavelength=float(rng.uniform(160, 420)),
                    phase=float(rng.uniform(0, 2 * np.pi)),
                    lanes=lanes,
                    parking=float(rng.choice([0.0, 2.4], p=[0.45, 0.55])),
                    sidewalk=float(rng.choice([0.0, 2.0, 3.0, 4.0], p=[0.1, 0.2, 0.35, 0.35])),
                    median=float(rng.uniform(1.5, 4.0) if wide and rng.random() < 0.25 else 0.0),
                )
            )
            first = first and not horizontal
            position += rng.uniform(70, 140)
        if horizontal:
            # the ego starts near the origin on road 0: keep the first road there
            roads.sort(key=lambda r: abs(r.base))
    return Town(roads)


@dataclass
class Prop:
    """A small static object drawn per frame (so that it can flicker): a box on the ground."""

    x: float
    y: float
    yaw: float
    label: int
    length: float
    width: float
    height: float


@dataclass
class WorldMap:
    """The rendered town over a window: labels relative to the ground, elevation, props."""

    origin: tuple[float, float]  # world xy of the corner of voxel (0, 0)
    labels: np.ndarray  # uint8 (NX, NY, ZW), heights relative to the local ground
    elevation: np.ndarray  # float32 (NX, NY) ground height in metres
    props: list[Prop] = field(default_factory=list)
    construction_sites: list[tuple[float, float, float]] = field(default_factory=list)
    parking_spots: list[tuple[float, float, float]] = field(default_factory=list)

    def index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest voxel indices (unclipped) of world points ``xy`` (..., 2)."""
        a = np.floor((xy[..., 0] - self.origin[0]) / VOXEL_SIZE).astype(np.int64)
        b = np.floor((xy[..., 1] - self.origin[1]) / VOXEL_SIZE).astype(np.int64)
        return a, b

    def elevation_at(self, xy: np.ndarray) -> np.ndarray:
        a, b = self.index(xy)
        nx, ny = self.elevation.shape
        return self.elevation[np.clip(a, 0, nx - 1), np.clip(b, 0, ny - 1)]


def smooth_noise(shape: tuple[int, int], cell: float, rng: np.random.Generator) -> np.ndarray:
    """Bilinear value noise in [0, 1) with features about ``cell`` pixels across."""
    coarse = rng.random((int(shape[0] / cell) + 2, int(shape[1] / cell) + 2))
    fa = np.arange(shape[0]) / cell
    fb = np.arange(shape[1]) / cell
    a0, b0 = fa.astype(int), fb.astype(int)
    ta, tb = (fa - a0)[:, None], (fb - b0)[None, :]
    c00 = coarse[a0[:, None], b0[None, :]]
    c10 = coarse[a0[:, None] + 1, b0[None, :]]
    c01 = coarse[a0[:, None], b0[None, :] + 1]
    c11 = coarse[a0[:, None] + 1, b0[None, :] + 1]
    return (c00 * (1 - ta) + c10 * ta) * (1 - tb) + (c01 * (1 - ta) + c11 * ta) * tb


def render_town(
    town: Town,
    bounds: tuple[float, float, float, float],
    height: int,
    rng: np.random.Generator,
    hills: float = 0.6,
    roughness: float = 0.4,
) -> WorldMap:
    """Rasterise the town inside ``bounds = (x0, y0, x1, y1)`` metres.

    ``height`` is the frame's Z size; the world keeps ``EXTRA_Z`` more voxels above it.
    ``hills`` is the amplitude in metres of the smooth ground elevation, ``roughness`` the
    share of the ground raised by one voxel in small patches.
    """
    x0, y0, x1, y1 = bounds
    nx, ny = int(np.ceil((x1 - x0) / VOXEL_SIZE)), int(np.ceil((y1 - y0) / VOXEL_SIZE))
    zw = height + EXTRA_Z
    xs = x0 + VOXEL_SIZE * (np.arange(nx) + 0.5)
    ys = y0 + VOXEL_SIZE * (np.arange(ny) + 0.5)
    world = WorldMap(
        (x0, y0), np.full((nx, ny, zw), FREE, np.uint8), np.zeros((nx, ny), np.float32)
    )

    # --- ground: roads, medians, sidewalks, shoulders; `beyond` = metres past the sidewalk
    drive = np.zeros((nx, ny), bool)
    median = np.zeros((nx, ny), bool)
    walk = np.zeros((nx, ny), bool)
    beyond = np.full((nx, ny), np.inf)
    inside = np.full((nx, ny), np.inf)  # metres past the nearest carriageway edge (< 0 on it)
    covered = np.zeros((nx, ny), np.int8)  # how many carriageways cover each cell
    for road in town.roads:
        d = road.distance(xs, ys)
        edge = d - road.halfwidth
        drive |= (edge < 0) & (d >= road.median / 2)
        median |= d < road.median / 2
        walk |= (edge >= 0) & (edge < road.sidewalk)
        beyond = np.minimum(beyond, edge - road.sidewalk)
        inside = np.minimum(inside, edge)
        covered += edge < 0
    ground = np.full((nx, ny), TERRAIN, np.uint8)
    ground[walk] = SIDEWALK
    ground[median & ~drive] = OTHER_FLAT
    ground[drive] = DRIVEABLE
    labels = world.labels
    labels[:, :, GROUND_K] = ground
    # a thin ground layer: two voxels thick, three in patches, terrain bumps one voxel up
    labels[:, :, GROUND_K - 1] = ground
    thick = smooth_noise((nx, ny), 40, rng) > 0.75
    labels[thick, GROUND_K - 2] = ground[thick]
    bumps = (ground == TERRAIN) & (smooth_noise((nx, ny), 12, rng) > 0.62)
    labels[bumps, GROUND_K + 1] = TERRAIN
    # an uneven surface: patches of ground one voxel higher (aggregated lidar is not flat)
    rough = smooth_noise((nx, ny), 10, rng) > 1 - roughness
    column = labels[rough]  # (N, ZW)
    column[:, 1:] = column[:, :-1].copy()
    column[:, 0] = FREE
    labels[rough] = column
    world.elevation[:] = hills * (2 * smooth_noise((nx, ny), 200, rng) - 1)

    _render_blocks(world, xs, ys, beyond, rng)
    _render_street_furniture(world, town, xs, ys, beyond, inside, covered, rng)
    return world


def _box_mask(
    xs: np.ndarray, ys: np.ndarray, cx: float, cy: float, yaw: float, length: float, width: float
) -> tuple[slice, slice, np.ndarray]:
    """Index window and mask of an oriented rectangle on the world grid."""
    reach = 0.5 * np.hypot(length, width) + VOXEL_SIZE
    a0, a1 = np.searchsorted(xs, [cx - reach, cx + reach])
    b0, b1 = np.searchsorted(ys, [cy - reach, cy + reach])
    dx, dy = xs[a0:a1, None] - cx, ys[None, b0:b1] - cy
    c, s = np.cos(yaw), np.sin(yaw)
    along, side = c * dx + s * dy, -s * dx + c * dy
    mask = (np.abs(along) <= length / 2) & (np.abs(side) <= width / 2)
    return slice(a0, a1), slice(b0, b1), mask


def _fill(
    world: WorldMap,
    window: tuple[slice, slice, np.ndarray],
    k0: int,
    k1: int,
    label: int,
    only_free: bool = False,
) -> None:
    sa, sb, mask = window
    block = world.labels[sa, sb, k0:k1]
    if only_free:
        block[mask & (block[..., 0] == FREE)] = label  # keeps what is there already
    else:
        block[mask] = label


def _tree(
    world: WorldMap, xs: np.ndarray, ys: np.ndarray, x: float, y: float, rng: np.random.Generator
) -> None:
    zw = world.labels.shape[2]
    radius = rng.uniform(2.0, 4.5)
    bottom = GROUND_K + 1 + int(rng.integers(2, 4))
    top = min(zw, bottom + int(rng.integers(5, 12)))
    _fill(world, _box_mask(xs, ys, x, y, 0.0, 0.45, 0.45), GROUND_K + 1, bottom, VEGETATION)
    sa, sb, _ = _box_mask(xs, ys, x, y, 0.0, 2 * radius, 2 * radius)
    zc = (bottom + top) / 2
    dx, dy = xs[sa, None, None] - x, ys[None, sb, None] - y
    dz = (np.arange(bottom, top)[None, None, :] - zc) * VOXEL_SIZE
    half_h = max((top - bottom) * VOXEL_SIZE / 2, 0.4)
    ragged = 0.75 + 0.35 * rng.random((dx.shape[0], dy.shape[1], top - bottom))
    ball = (dx**2 + dy**2) / radius**2 + dz**2 / half_h**2 <= ragged
    block = world.labels[sa, sb, bottom:top]
    block[ball & (block == FREE)] = VEGETATION


def _render_blocks(
    world: WorldMap, xs: np.ndarray, ys: np.ndarray, beyond: np.ndarray, rng: np.random.Generator
) -> None:
    """Lots between the roads: buildings, parks, open terrain, plazas and parking lots."""
    zw = world.labels.shape[2]
    edges_x = np.cumsum(
        np.concatenate([[xs[0]], rng.uniform(16, 34, size=int((xs[-1] - xs[0]) / 16) + 2)])
    )
    edges_y = np.cumsum(
        np.concatenate([[ys[0]], rng.uniform(16, 34, size=int((ys[-1] - ys[0]) / 16) + 2)])
    )
    kinds = ["building", "park", "open", "plaza", "parking", "hedged"]
    for ax0, ax1 in itertools.pairwise(edges_x):
        for by0, by1 in itertools.pairwise(edges_y):
            a0, a1 = np.searchsorted(xs, [ax0, ax1])
            b0, b1 = np.searchsorted(ys, [by0, by1])
            if a1 <= a0 or b1 <= b0:
                continue
            lot = beyond[a0:a1, b0:b1]
            if not np.any(lot > 0):
                continue
            kind = rng.choice(kinds, p=[0.72, 0.09, 0.05, 0.03, 0.04, 0.07])
            cx, cy = (ax0 + ax1) / 2, (by0 + by1) / 2
            if kind == "building":
                setback = rng.uniform(0.3, 3.0)
                if rng.random() < 0.3:  # a paved forecourt
                    yard = (lot > 0) & (lot < setback + 3.0)
                    world.labels[a0:a1, b0:b1, GROUND_K - 1 : GROUND_K + 1][yard] = OTHER_FLAT
                for _ in range(int(rng.integers(1, 3))):
                    length = rng.uniform(0.4, 0.9) * (ax1 - ax0)
                    width = rng.uniform(0.4, 0.9) * (by1 - by0)
                    bx = cx + rng.uniform(-0.2, 0.2) * (ax1 - ax0)
                    by = cy + rng.uniform(-0.2, 0.2) * (by1 - by0)
                    sa, sb, mask = _box_mask(
                        xs, ys, bx, by, rng.uniform(-0.15, 0.15), length, width
                    )
                    mask &= beyond[sa, sb] > setback
                    top = min(zw, GROUND_K + int(rng.choice([7, 10, 30, 30, 30, 30])))
                    world.labels[sa, sb, GROUND_K - 1 : top][mask] = MANMADE
                if rng.random() < 0.25:  # a fence along the lot front
                    sa, sb = slice(a0, a1), slice(b0, b1)
                    front = (beyond[sa, sb] > 0.2) & (beyond[sa, sb] < 0.6)
                    block = world.labels[sa, sb, GROUND_K + 1 : GROUND_K + int(rng.integers(3, 6))]
                    block[front & (block[..., 0] == FREE)] = MANMADE
            elif kind in ("park", "open", "hedged"):
                count = {"park": 8, "open": 1, "hedged": 3}[kind] * (ax1 - ax0) * (by1 - by0) / 400
                for _ in range(rng.poisson(count)):
                    tx, ty = rng.uniform(ax0, ax1), rng.uniform(by0, by1)
                    ia, ib = np.searchsorted(xs, tx), np.searchsorted(ys, ty)
                    if 0 <= ia < len(xs) and 0 <= ib < len(ys) and beyond[ia, ib] > 2.0:
                        _tree(world, xs, ys, tx, ty, rng)
                if kind != "open":
                    bushes = (lot > 0.3) & (
                        smooth_noise(lot.shape, 6, rng) > (0.6 if kind == "park" else 0.4)
                    )
                    if kind == "hedged":
                        bushes |= (lot > 0.3) & (lot < 1.3)
                    block = world.labels[
                        a0:a1, b0:b1, GROUND_K + 1 : GROUND_K + int(rng.integers(2, 5))
                    ]
                    block[bushes & (block[..., 0] == FREE)] = VEGETATION
            elif kind == "plaza":
                flat = lot > 0
                world.labels[a0:a1, b0:b1, GROUND_K][flat] = OTHER_FLAT
                for _ in range(rng.poisson(4)):
                    world.props.append(
                        Prop(
                            rng.uniform(ax0, ax1),
                            rng.uniform(by0, by1),
                            rng.uniform(0, np.pi),
                            OTHERS,
                            rng.uniform(0.5, 1.5),
                            rng.uniform(0.5, 1.2),
                            rng.uniform(0.6, 1.4),
                        )
                    )
            else:  # parking lot: driveable ground with rows of parked cars (agents.py)
                flat = lot > 0.5
                world.labels[a0:a1, b0:b1, GROUND_K][flat] = DRIVEABLE
                for px in np.arange(ax0 + 3, ax1 - 3, 2.8):
                    for py in (cy - 3.5, cy + 3.5):
                        ia, ib = np.searchsorted(xs, px), np.searchsorted(ys, py)
                        if (
                            0 <= ia < len(xs)
                            and 0 <= ib < len(ys)
                            and beyond[ia, ib] > 2.5
                            and rng.random() < 0.7
                        ):
                            world.parking_spots.append((px, py, np.pi / 2))


def _render_street_furniture(
    world: WorldMap,
    town: Town,
    xs: np.ndarray,
    ys: np.ndarray,
    beyond: np.ndarray,
    inside: np.ndarray,
    covered: np.ndarray,
    rng: np.random.Generator,
) -> None:
    """Street trees, light poles, roadside barriers, construction sites with cones, clutter."""
    zw = world.labels.shape[2]

    def at(field: np.ndarray, px: float, py: float, default: float) -> float:
        ia, ib = np.searchsorted(xs, px), np.searchsorted(ys, py)
        if 0 <= ia < len(xs) and 0 <= ib < len(ys):
            return float(field[ia, ib])
        return default

    x0, x1, y0, y1 = xs[0], xs[-1], ys[0], ys[-1]
    for road in town.roads:
        lo, hi = (x0, x1) if road.horizontal else (y0, y1)
        centre = road.centreline(lo - 5, hi + 5, step=1.0)
        if not _touches(centre.points, x0, y0, x1, y1):
            continue
        for side in (-1.0, 1.0):
            curb = centre.offset(side * (road.halfwidth + road.sidewalk + 0.8))
            spacing = rng.uniform(6, 12) if rng.random() < 0.75 else 1e9
            for s in np.arange(rng.uniform(0, 5), curb.length, min(spacing, curb.length + 1)):
                (px, py), _ = curb.at(s)
                if at(beyond, px, py, -1) > 0.3:
                    _tree(world, xs, ys, px, py, rng)
            edge = centre.offset(side * (road.halfwidth + max(road.sidewalk - 0.4, 0.2)))
            for s in np.arange(rng.uniform(0, 25), edge.length, rng.uniform(12, 25)):
                (px, py), _ = edge.at(s)
                if at(inside, px, py, -1) > 0.1:
                    _fill(
                        world, _box_mask(xs, ys, px, py, 0.0, 0.35, 0.35), GROUND_K + 1, zw, MANMADE
                    )
            for s in np.arange(rng.uniform(0, 20), edge.length, rng.uniform(10, 25)):
                (px, py), yaw = edge.at(s)
                if at(inside, px, py, -1) > 0.1:
                    world.props.append(
                        Prop(
                            px,
                            py,
                            float(yaw),
                            OTHERS,
                            rng.uniform(0.4, 0.9),
                            rng.uniform(0.4, 0.9),
                            rng.uniform(0.6, 1.2),
                        )
                    )
            if rng.random() < 0.45:  # a run of roadside barrier
                guard = centre.offset(side * (road.halfwidth - 0.35))
                start = rng.uniform(0, max(guard.length - 40, 1))
                for s in np.arange(start, min(start + rng.uniform(15, 45), guard.length), 0.4):
                    (px, py), yaw = guard.at(s)
                    if at(covered, px, py, 0) == 1:
                        _fill(
                            world,
                            _box_mask(xs, ys, px, py, float(yaw), 0.5, 0.5),
                            GROUND_K + 1,
                            GROUND_K + 3,
                            BARRIER,
                        )
            if rng.random() < 0.8:  # a few traffic cones on the road edge
                line = centre.offset(side * (road.halfwidth - 0.5))
                start = rng.uniform(0, line.length)
                for s in start + np.arange(int(rng.integers(3, 11))) * rng.uniform(1.0, 2.5):
                    (px, py), _ = line.at(s)
                    if at(covered, px, py, 0) == 1:
                        world.props.append(Prop(float(px), float(py), 0.0, CONE, 0.4, 0.4, 0.7))
            if road.parking > 0 and rng.random() < 0.3:  # a construction site on the parking strip
                site = centre.offset(side * (road.halfwidth - road.parking / 2))
                s0 = rng.uniform(0, max(site.length - 30, 1))
                (sx, sy), yaw = site.at(s0 + 10)
                world.construction_sites.append((float(sx), float(sy), float(yaw)))
                fence = centre.offset(side * (road.halfwidth - road.parking - 0.1))
                for s in np.arange(s0, s0 + 20, 0.4):
                    (px, py), fyaw = fence.at(s)
                    if at(covered, px, py, 0) == 1:
                        _fill(
                            world,
                            _box_mask(xs, ys, px, py, float(fyaw), 0.5, 0.5),
                            GROUND_K + 1,
                            GROUND_K + 3,
                            BARRIER,
                            only_free=True,
                        )
                for s in np.arange(s0 - 12, s0 + 32, rng.uniform(2.0, 4.0)):
                    if s0 <= s < s0 + 20:
                        continue
                    (px, py), _ = fence.at(s)
                    if at(covered, px, py, 0) == 1:
                        world.props.append(Prop(float(px), float(py), 0.0, CONE, 0.4, 0.4, 0.7))
        if road.median > 0:
            for s in np.arange(0, centre.length, 0.4):
                if rng.random() < 0.3:
                    (px, py), yaw = centre.at(s)
                    if at(covered, px, py, 0) == 0:
                        _fill(
                            world,
                            _box_mask(xs, ys, px, py, float(yaw), 0.4, 0.4),
                            GROUND_K + 1,
                            GROUND_K + 2,
                            VEGETATION,
                            only_free=True,
                        )


def _touches(
    points: np.ndarray, x0: float, y0: float, x1: float, y1: float, margin: float = 30.0
) -> bool:
    inside = (points[:, 0] > x0 - margin) & (points[:, 0] < x1 + margin)
    inside &= (points[:, 1] > y0 - margin) & (points[:, 1] < y1 + margin)
    return bool(np.any(inside))
