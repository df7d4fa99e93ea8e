"""Room layouts: floor outline, furniture, small objects, and the navigation grid.

Coordinates as AI2-THOR (metres): x right, y up, z forward; the floor is y = 0. Every
instance is an axis-aligned box (yaw 0/90/180/270) made of one or two render parts
(seat shapes). Every draw comes from the numpy Generator handed in, so a layout depends
only on that generator's seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from ditaeval.world.builtin.catalog import (
    CATALOG,
    FREE_MARGIN,
    FRONT_HEIGHT,
    MOUNT_HEIGHT,
    ROOM_PROGRAM,
    ROOM_SIZE,
    ROOM_SIZES,
    SEAT_SHAPE,
    SURFACE_ON_BACK,
)
from ditaeval.world.classes import ROOM_TARGETS
from ditaeval.world.scene import GRID_STEP

WALL_HEIGHT = 2.5
WALL_THICKNESS = 0.1
AGENT_RADIUS = 0.2  # metres of clearance the agent needs around its position
RASTER = 0.025  # metres per cell of the clearance raster
BLOCKING_BELOW = 1.6  # anything whose bottom is lower than this blocks the agent


@dataclass
class Instance:
    type: str
    center: np.ndarray  # [3] metres
    extent: np.ndarray  # [3] world-axis size (x, y, z) metres
    size: tuple[float, float, float]  # local (width, height, depth)
    yaw: int  # degrees, direction the front faces (0: +z, 90: +x)
    color: tuple[int, int, int]
    parts: list[tuple[np.ndarray, np.ndarray]]  # world AABBs (low [3], high [3]) to render
    wall: int | None = None  # index of the wall it stands or hangs against
    surface: tuple[float, float, float, float, float] | None = None  # x0, x1, z0, z1, y
    on_surface: list = field(default_factory=list)  # footprints already on the surface

    @property
    def low(self) -> np.ndarray:
        return self.center - self.extent / 2

    @property
    def high(self) -> np.ndarray:
        return self.center + self.extent / 2

    def object_id(self) -> str:
        x, y, z = (float(v) for v in self.center)
        return f"{self.type}|{x:+06.2f}|{y:+06.2f}|{z:+06.2f}"


@dataclass
class Layout:
    room: str
    outline: list[tuple[float, float]]  # counter-clockwise (x, z)
    bounds: tuple[float, float]  # width, depth of the bounding rectangle (origin 0, 0)
    cut: tuple[float, float, float, float] | None  # removed rectangle x0, x1, z0, z1 (L)
    instances: list[Instance]

    @property
    def walls(self) -> list[tuple[tuple[float, float], tuple[float, float]]]:
        points = self.outline
        return [(points[i], points[(i + 1) % len(points)]) for i in range(len(points))]

    def inside(self, x0: float, x1: float, z0: float, z1: float) -> bool:
        """The rectangle lies on the floor."""
        width, depth = self.bounds
        if x0 < -1e-9 or z0 < -1e-9 or x1 > width + 1e-9 or z1 > depth + 1e-9:
            return False
        if self.cut is not None:
            c0, c1, d0, d1 = self.cut
            if x0 < c1 - 1e-9 and x1 > c0 + 1e-9 and z0 < d1 - 1e-9 and z1 > d0 + 1e-9:
                return False
        return True


def _grid_value(rng: np.random.Generator, low: float, high: float) -> float:
    steps = int(round((high - low) / GRID_STEP))
    return low + GRID_STEP * int(rng.integers(steps + 1))


def make_outline(room: str, rng: np.random.Generator):
    (w_low, w_high), (d_low, d_high), l_share = ROOM_SIZE[room]
    width, depth = _grid_value(rng, w_low, w_high), _grid_value(rng, d_low, d_high)
    if rng.random() < l_share:
        cut_w = _grid_value(rng, 0.25 * width, 0.4 * width)
        cut_d = _grid_value(rng, 0.25 * depth, 0.4 * depth)
        # Cut the corner at (width, depth): outline counter-clockwise in (x, z).
        outline = [(0.0, 0.0), (width, 0.0), (width, depth - cut_d), (width - cut_w, depth - cut_d),
                   (width - cut_w, depth), (0.0, depth)]
        cut = (width - cut_w, width, depth - cut_d, depth)
    else:
        outline = [(0.0, 0.0), (width, 0.0), (width, depth), (0.0, depth)]
        cut = None
    return outline, (width, depth), cut


def _extent(size, yaw):
    width, height, depth = size
    return np.array([width, height, depth]) if yaw in (0, 180) else np.array([depth, height, width])


def _parts(kind: str, center: np.ndarray, extent: np.ndarray, yaw: int):
    """Render boxes of an instance; seat shapes split into a seat and a backrest."""
    low, high = center - extent / 2, center + extent / 2
    if kind not in SEAT_SHAPE:
        return [(low, high)]
    seat_share, back_share = SEAT_SHAPE[kind]
    seat_top = low[1] + seat_share * extent[1]
    facing = np.array([np.sin(np.deg2rad(yaw)), 0.0, np.cos(np.deg2rad(yaw))]).round()
    axis = 0 if abs(facing[0]) > 0 else 2
    back_depth = back_share * extent[axis]
    back_low, back_high = low.copy(), high.copy()
    if facing[axis] > 0:  # front towards +axis: the backrest is at the low end
        back_high[axis] = low[axis] + back_depth
    else:
        back_low[axis] = high[axis] - back_depth
    seat_high = high.copy()
    seat_high[1] = seat_top
    return [(low, seat_high), (back_low, back_high)]


def _surface(kind: str, parts) -> tuple[float, float, float, float, float]:
    if kind in SEAT_SHAPE:
        (seat_low, seat_high), (back_low, back_high) = parts
        if kind in SURFACE_ON_BACK:
            return back_low[0], back_high[0], back_low[2], back_high[2], back_high[1]
        x0, x1, z0, z1 = seat_low[0], seat_high[0], seat_low[2], seat_high[2]
        # the seat in front of the backrest
        if back_low[0] > x0 + 1e-9:
            x1 = back_low[0]
        elif back_high[0] < x1 - 1e-9:
            x0 = back_high[0]
        elif back_low[2] > z0 + 1e-9:
            z1 = back_low[2]
        else:
            z0 = back_high[2]
        return x0, x1, z0, z1, seat_high[1]
    low, high = parts[0]
    return low[0], high[0], low[2], high[2], high[1]


class Placer:
    """Places the room program's instances one by one, keeping the floor connected."""

    def __init__(self, room: str, rng: np.random.Generator):
        self.room = room
        self.rng = rng
        self.outline, self.bounds, self.cut = make_outline(room, rng)
        self.layout = Layout(room, self.outline, self.bounds, self.cut, [])
        self.sizes = ROOM_SIZES.get(room, {})
        self.nav = Navigation(self.layout)
        self.reachable = self.nav.largest_component_size()
        self.free = int(self.nav.cell_free.sum())
        self.covered: set[int] = set()

    # -- helpers -------------------------------------------------------------------------------
    def size_of(self, kind: str) -> tuple[float, float, float]:
        width, height, depth = self.sizes.get(kind, CATALOG[kind][:3])
        scale = self.rng.uniform(0.9, 1.1, size=3)
        return (round(width * scale[0], 3), round(height * scale[1], 3), round(depth * scale[2], 3))

    def make(self, kind, center, size, yaw, wall=None) -> Instance:
        center = np.asarray(center, dtype=np.float64)
        extent = _extent(size, yaw)
        parts = _parts(kind, center, extent, yaw)
        instance = Instance(kind, center, extent, size, yaw, CATALOG[kind][3], parts, wall)
        instance.surface = _surface(kind, parts)
        return instance

    def floor_overlap(self, low, high, gap=0.02) -> bool:
        for other in self.layout.instances:
            if other.low[1] >= BLOCKING_BELOW:
                continue
            if (low[0] < other.high[0] + gap and high[0] > other.low[0] - gap
                    and low[2] < other.high[2] + gap and high[2] > other.low[2] - gap
                    and low[1] < other.high[1] and high[1] > other.low[1]):
                return True
        return False

    def wall_frame(self, wall: int):
        (ax, az), (bx, bz) = self.layout.walls[wall]
        length = float(np.hypot(bx - ax, bz - az))
        direction = np.array([(bx - ax) / length, (bz - az) / length])
        normal = np.array([-direction[1], direction[0]])  # inward (interior on the left)
        yaw = int(round(np.rad2deg(np.arctan2(normal[0], normal[1])))) % 360
        return np.array([ax, az]), direction, normal, length, yaw

    def accept_floor(self, instance: Instance) -> bool:
        low, high = instance.low, instance.high
        if not self.layout.inside(low[0], high[0], low[2], high[2]) or self.floor_overlap(low, high):
            return False
        self.layout.instances.append(instance)
        nav = Navigation(self.layout)
        after = nav.largest_component_size()
        free = int(nav.cell_free.sum())
        # reject a placement that cuts part of the floor off (beyond the cells it covers)
        if after < self.reachable - (self.free - free) - 2 or after < 0.3 * nav.floor_cells:
            self.layout.instances.pop()
            return False
        self.nav, self.reachable, self.free = nav, after, free
        return True

    # -- placements -----------------------------------------------------------------------------
    def place_wall(self, kind: str, parents: tuple[str, ...]) -> Instance | None:
        size = self.size_of(kind)
        near = self.present(parents)
        for _ in range(30):
            if near and self.rng.random() < 0.7:
                anchor = near[int(self.rng.integers(len(near)))]
                if anchor.wall is None:
                    continue
                wall = anchor.wall
                origin, direction, normal, length, yaw = self.wall_frame(wall)
                along = float(np.dot(anchor.center[[0, 2]] - origin, direction))
                side = 1 if self.rng.random() < 0.5 else -1
                t = along + side * (anchor.size[0] / 2 + size[0] / 2 + self.rng.uniform(0.02, 0.15))
            else:
                wall = int(self.rng.integers(len(self.layout.walls)))
                origin, direction, normal, length, yaw = self.wall_frame(wall)
                if length < size[0] + 0.1:
                    continue
                t = self.rng.uniform(size[0] / 2 + 0.02, length - size[0] / 2 - 0.02)
            gap = 0.8 if kind in ("ShowerDoor", "ShowerGlass") else 0.01
            xz = origin + direction * t + normal * (gap + size[2] / 2)
            instance = self.make(kind, (xz[0], size[1] / 2, xz[1]), size, yaw, wall)
            if self.accept_floor(instance):
                return instance
        return None

    def place_free(self, kind: str, parents: tuple[str, ...]) -> Instance | None:
        size = self.size_of(kind)
        width, depth = self.bounds
        near = self.present(parents)
        for _ in range(40):
            yaw = int(self.rng.integers(4)) * 90
            extent = _extent(size, yaw)
            if near and self.rng.random() < 0.8:
                anchor = near[int(self.rng.integers(len(near)))]
                angle = self.rng.uniform(0, 2 * np.pi)
                reach = max(anchor.extent[0], anchor.extent[2]) / 2 + max(extent[0], extent[2]) / 2
                distance = reach + self.rng.uniform(0.1, 0.6)
                x = anchor.center[0] + distance * np.cos(angle)
                z = anchor.center[2] + distance * np.sin(angle)
                # face the anchor
                yaw = int(round(np.rad2deg(np.arctan2(anchor.center[0] - x, anchor.center[2] - z)) / 90)) * 90 % 360
                extent = _extent(size, yaw)
            else:
                x = self.rng.uniform(FREE_MARGIN + extent[0] / 2, width - FREE_MARGIN - extent[0] / 2)
                z = self.rng.uniform(FREE_MARGIN + extent[2] / 2, depth - FREE_MARGIN - extent[2] / 2)
            instance = self.make(kind, (x, size[1] / 2, z), size, yaw)
            low, high = instance.low, instance.high
            if min(low[0], low[2]) < 0.3 or high[0] > width - 0.3 or high[2] > depth - 0.3:
                continue
            if self.accept_floor(instance):
                return instance
        return None

    def mount_overlap(self, wall: int, low, high) -> bool:
        for other in self.layout.instances:
            if other.wall != wall:
                continue
            if np.all(low < other.high - 1e-6) and np.all(high > other.low + 1e-6):
                return True
        return False

    def place_mount(self, kind: str, parents: tuple[str, ...]) -> Instance | None:
        size = self.size_of(kind)
        low_h, high_h = MOUNT_HEIGHT[kind]
        near = [p for p in self.present(parents) if p.wall is not None]
        for _ in range(40):
            if near and self.rng.random() < 0.85:
                anchor = near[int(self.rng.integers(len(near)))]
                wall = anchor.wall
                origin, direction, normal, length, yaw = self.wall_frame(wall)
                t = float(np.dot(anchor.center[[0, 2]] - origin, direction)) + self.rng.uniform(-0.2, 0.2)
                height = max(self.rng.uniform(low_h, high_h), anchor.high[1] + size[1] / 2 + 0.08)
            else:
                wall = int(self.rng.integers(len(self.layout.walls)))
                origin, direction, normal, length, yaw = self.wall_frame(wall)
                if length < size[0] + 0.2:
                    continue
                t = self.rng.uniform(size[0] / 2 + 0.1, length - size[0] / 2 - 0.1)
                height = self.rng.uniform(low_h, high_h)
            if t - size[0] / 2 < 0.05 or t + size[0] / 2 > length - 0.05:
                continue
            if height + size[1] / 2 > WALL_HEIGHT - 0.05:
                continue
            xz = origin + direction * t + normal * (0.005 + size[2] / 2)
            instance = self.make(kind, (xz[0], height, xz[1]), size, yaw, wall)
            if self.mount_overlap(wall, instance.low, instance.high):
                continue
            if instance.low[1] < BLOCKING_BELOW:
                if not self.accept_floor(instance):
                    continue
            else:
                self.layout.instances.append(instance)
            return instance
        return None

    def place_front(self, kind: str, parents: tuple[str, ...]) -> Instance | None:
        hosts = [p for p in self.present(parents) if p.wall is not None]
        if not hosts:
            return None
        size = self.size_of(kind)
        low_share, high_share = FRONT_HEIGHT[kind]
        for _ in range(30):
            host = hosts[int(self.rng.integers(len(hosts)))]
            _, direction, normal, _, yaw = self.wall_frame(host.wall)
            width = host.size[0]
            if width < size[0] + 0.04:
                continue
            along = self.rng.uniform(-(width - size[0]) / 2 + 0.02, (width - size[0]) / 2 - 0.02)
            height = host.low[1] + self.rng.uniform(low_share, high_share) * host.extent[1]
            front = host.center[[0, 2]] + normal * (host.size[2] / 2 + size[2] / 2)
            xz = front + direction * along
            instance = self.make(kind, (xz[0], height, xz[1]), size, yaw, host.wall)
            if instance.high[1] > host.high[1] or instance.low[1] < 0.02:
                continue
            if self.mount_overlap(host.wall, instance.low, instance.high):
                continue
            self.layout.instances.append(instance)
            return instance
        return None

    def place_cover(self, kind: str, parents: tuple[str, ...]) -> Instance | None:
        windows = [w for w in self.present(parents) if w.wall is not None and id(w) not in self.covered]
        if not windows:
            return None
        window = windows[int(self.rng.integers(len(windows)))]
        self.covered.add(id(window))
        _, direction, normal, _, yaw = self.wall_frame(window.wall)
        grow = 1.25 if kind == "Curtains" else 1.05
        width, _, depth = self.size_of(kind)
        height = min(window.size[1] * grow, 2 * (WALL_HEIGHT - window.center[1]) - 0.05,
                     2 * window.center[1] - 0.05)
        size = (round(window.size[0] * grow, 3), round(height, 3), depth)
        xz = window.center[[0, 2]] + normal * (window.size[2] / 2 + 0.03 + depth / 2)
        instance = self.make(kind, (xz[0], window.center[1], xz[1]), size, yaw, None)
        self.layout.instances.append(instance)
        return instance

    def place_on(self, kind: str, parents: tuple[str, ...]) -> Instance | None:
        size = self.size_of(kind)
        classes = [p for p in parents if self.present((p,))]
        if not classes:
            return None
        weights = np.array([0.6, 0.3, 0.1, 0.05][:len(classes)])
        for _ in range(30):
            parent_class = classes[int(self.rng.choice(len(classes), p=weights / weights.sum()))]
            hosts = self.present((parent_class,))
            host = hosts[int(self.rng.integers(len(hosts)))]
            x0, x1, z0, z1, top = host.surface
            yaw = host.yaw if kind == "Television" else int(self.rng.integers(4)) * 90
            extent = _extent(size, yaw)
            if x1 - x0 < extent[0] + 0.02 or z1 - z0 < extent[2] + 0.02:
                continue
            x = self.rng.uniform(x0 + extent[0] / 2 + 0.01, x1 - extent[0] / 2 - 0.01)
            z = self.rng.uniform(z0 + extent[2] / 2 + 0.01, z1 - extent[2] / 2 - 0.01)
            if top + size[1] > WALL_HEIGHT - 0.05:
                continue
            low = np.array([x - extent[0] / 2, z - extent[2] / 2])
            high = np.array([x + extent[0] / 2, z + extent[2] / 2])
            if any(np.all(low < h) and np.all(high > lo) for lo, h in host.on_surface):
                continue
            instance = self.make(kind, (x, top + size[1] / 2 + 0.001, z), size, yaw, None)
            host.on_surface.append((low, high))
            self.layout.instances.append(instance)
            return instance
        return None

    def present(self, classes: tuple[str, ...]) -> list[Instance]:
        return [i for i in self.layout.instances if i.type in classes]


def generate_layout(room: str, rng: np.random.Generator) -> Layout:
    """One room: outline, then the room program in order (targets chosen to hold >= 4)."""
    placer = Placer(room, rng)
    targets = ROOM_TARGETS[room]
    wanted = set(targets)
    # Each scene holds most of its room's targets: drop at most len - 4 of them.
    dropped = [t for t in targets if rng.random() > 0.9]
    wanted -= set(dropped[: max(0, len(targets) - 4)])
    place = {"wall": placer.place_wall, "free": placer.place_free, "mount": placer.place_mount,
             "front": placer.place_front, "cover": placer.place_cover, "on": placer.place_on}
    for kind, probability, low, high, placement, parents in ROOM_PROGRAM[room]:
        draw = rng.random()
        is_target = kind in targets
        if (is_target and kind not in wanted) or (not is_target and draw > probability):
            continue
        count = int(rng.integers(low, high + 1))
        for _ in range(count):
            place[placement](kind, parents)
    return placer.layout


class Navigation:
    """Reachable 0.25 m grid points and the legal MoveAhead links between them.

    A point is reachable when the disc of ``AGENT_RADIUS`` around it lies on the floor and
    clear of every blocking instance; a move (straight or diagonal) is legal when the
    points along the way keep the same clearance.
    """

    def __init__(self, layout: Layout):
        self.layout = layout
        width, depth = layout.bounds
        nx_, nz_ = int(round(width / RASTER)), int(round(depth / RASTER))
        free = np.zeros((nx_ + 2, nz_ + 2), dtype=bool)  # a blocked border all round
        free[1:-1, 1:-1] = True
        if layout.cut is not None:
            c0, c1, d0, d1 = (int(round(v / RASTER)) for v in layout.cut)
            free[1 + c0:1 + c1, 1 + d0:1 + d1] = False
        for instance in layout.instances:
            low, high = instance.low, instance.high
            if low[1] >= BLOCKING_BELOW:
                continue
            i0, i1 = int(np.floor(low[0] / RASTER)), int(np.ceil(high[0] / RASTER))
            k0, k1 = int(np.floor(low[2] / RASTER)), int(np.ceil(high[2] / RASTER))
            free[1 + max(i0, 0):1 + max(i1, 0), 1 + max(k0, 0):1 + max(k1, 0)] = False
        # clearance (metres) at raster cell corners: distance to the nearest blocked cell
        self.clearance = ndimage.distance_transform_edt(free) * RASTER
        self.points_x = np.arange(1, int(round(width / GRID_STEP))) * GRID_STEP
        self.points_z = np.arange(1, int(round(depth / GRID_STEP))) * GRID_STEP
        self.cell_free = self._clear(*np.meshgrid(self.points_x, self.points_z, indexing="ij"))
        self.floor_cells = int(self.cell_free.size)

    def _clear(self, x, z) -> np.ndarray:
        i = np.clip(np.round(np.asarray(x) / RASTER).astype(int), 0, self.clearance.shape[0] - 2)
        k = np.clip(np.round(np.asarray(z) / RASTER).astype(int), 0, self.clearance.shape[1] - 2)
        # the raster cell corner at (x, z) touches cells i, i+1 (offset by the border)
        corner = np.minimum.reduce([self.clearance[i, k], self.clearance[i + 1, k],
                                    self.clearance[i, k + 1], self.clearance[i + 1, k + 1]])
        return corner >= AGENT_RADIUS

    def moves(self) -> np.ndarray:
        """int [M, 4] legal moves (i, k) -> (i + di, k + dk) for the 8 headings, between free points."""
        free = self.cell_free
        out = []
        for di, dk in ((0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1)):
            src_i, src_k = np.nonzero(free)
            dst_i, dst_k = src_i + di, src_k + dk
            ok = (dst_i >= 0) & (dst_i < free.shape[0]) & (dst_k >= 0) & (dst_k < free.shape[1])
            src_i, src_k, dst_i, dst_k = src_i[ok], src_k[ok], dst_i[ok], dst_k[ok]
            ok = free[dst_i, dst_k]
            for share in (0.25, 0.5, 0.75):  # the swept path keeps the clearance
                x = self.points_x[src_i] + share * di * GRID_STEP
                z = self.points_z[src_k] + share * dk * GRID_STEP
                ok &= self._clear(x, z)
            out.append(np.stack([src_i[ok], src_k[ok], dst_i[ok], dst_k[ok]], axis=1))
        return np.concatenate(out)

    def components(self) -> np.ndarray:
        """int [nx, nz] label of the connected component (0 where not free)."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        shape = self.cell_free.shape
        moves = self.moves()
        labels = np.zeros(shape, dtype=np.int64)
        if not len(moves):
            labels[self.cell_free] = np.arange(1, int(self.cell_free.sum()) + 1)
            return labels
        m = moves
        src = m[:, 0] * shape[1] + m[:, 1]
        dst = m[:, 2] * shape[1] + m[:, 3]
        size = shape[0] * shape[1]
        graph = coo_matrix((np.ones(len(src)), (src, dst)), shape=(size, size))
        _, comp = connected_components(graph, directed=False)
        flat = np.where(self.cell_free.reshape(-1), comp + 1, 0)
        return flat.reshape(shape)

    def largest_component_size(self) -> int:
        labels = self.components()
        if not labels.any():
            return 0
        counts = np.bincount(labels[labels > 0])
        return int(counts.max())

    def reachable_points(self) -> tuple[np.ndarray, list[tuple[int, int, int, int]]]:
        """(points [G, 2] x, z of the largest component, its legal moves as point indices)."""
        labels = self.components()
        counts = np.bincount(labels[labels > 0])
        counts[0] = 0
        keep = labels == int(np.argmax(counts))
        index = -np.ones(keep.shape, dtype=np.int64)
        ii, kk = np.nonzero(keep)
        index[ii, kk] = np.arange(len(ii))
        points = np.stack([self.points_x[ii], self.points_z[kk]], axis=1)
        m = self.moves()
        m = m[keep[m[:, 0], m[:, 1]] & keep[m[:, 2], m[:, 3]]]
        links = list(zip(index[m[:, 0], m[:, 1]].tolist(), index[m[:, 2], m[:, 3]].tolist(), strict=True))
        return points, links
