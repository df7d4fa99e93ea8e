"""Camera, ray casting (embreex, Intel Embree) and per-state detections.

Camera: pinhole, horizontal and vertical FOV ``FOV_DEG`` = 90 degrees on a square
``FRAME_SIZE`` = 300 pixel frame, at ``CAMERA_HEIGHT`` = 1.5 m above the agent's grid
point; yaw = the state's rotation (0 faces +z, 90 faces +x), pitch = the horizon (30 looks
30 degrees down). Pixel (u, v) (u right, v down) looks along
``right * (u + 0.5 - 150) / 150 - up * (v + 0.5 - 150) / 150 + forward``.

All 16 states of a grid point share the camera centre, so rays are cast once per point
over an equirectangular panorama (``PANO_COLUMNS`` azimuths x rows of ``PANO_STEP_DEG``
elevation); each state's id buffer (``ID_SAMPLES`` squared pixel samples, one per 5x5
block of the 300 frame) and RGB frame are looked up from it. Detection of an instance in
a state: at least one id sample shows it, or, for an instance whose projected box is
smaller than two samples, a ray from the camera to its centre or top centre hits it first
(so small far objects are found too). Its box is its exact projected box (the 8 corners
of its box through the camera) clipped to the frame and to the samples that show it
(widened by one sample), i.e. the tight box over its visible pixels up to one sample
where it is partly occluded.

Visible (visible_object_map): detected, and the horizontal (x, z) distance from the
agent's grid point to the nearest point of the instance's box footprint is at most
``VISIBILITY_DISTANCE`` = 1.5 m.
"""

from __future__ import annotations

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from ditaeval.world.builtin.layout import WALL_HEIGHT, WALL_THICKNESS, Layout
from ditaeval.world.scene import FRAME_SIZE, HORIZONS, ROTATIONS

FOV_DEG = 90.0
CAMERA_HEIGHT = 1.5
VISIBILITY_DISTANCE = 1.5
PANO_COLUMNS = 200  # 1.8 degrees per column; divisible by 8 so rotations shift whole columns
PANO_STEP_DEG = 1.8
PANO_TOP_DEG = 46.8  # highest elevation a horizon-0 view sees is 45
PANO_ROWS = 69  # down to -77.4 degrees (a horizon-30 view sees down to -75)
ID_SAMPLES = 60  # id samples per frame side (one per 5x5 pixels)
FRAME_PIXELS = 64  # side of the stored RGB frame
SAMPLE_PIXELS = FRAME_SIZE // ID_SAMPLES  # side of the frame block one id sample stands for
MIN_DEPTH = 0.02  # metres in front of the camera below which a point is not projected

STRUCTURE = {"wall": -1, "floor": -2, "ceiling": -3}
MISS = -4
_BOX_TRIANGLES = np.array([  # corner index = 4*x + 2*y + z of (low, high) choices
    (0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5),  # x low, x high
    (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6),  # y low, y high
    (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3),  # z low, z high
])
# Shade per box face (x faces, y bottom, y top, z faces): light from above and +x.
_FACE_SHADE = np.array([0.72, 0.72, 0.85, 0.85, 0.5, 0.5, 1.0, 1.0, 0.62, 0.62, 0.78, 0.78])


def box_corners(low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """float [8, 3], corner 4*i + 2*j + k takes (low|high) per axis from bits i, j, k."""
    bits = np.array([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], dtype=bool)
    return np.where(bits, high, low)


class SceneMesh:
    """Every box of a layout as triangles, with the owner and colour of each triangle."""

    def __init__(self, layout: Layout, wall_color, floor_color, ceiling_color):
        boxes, owners, colors = [], [], []
        for index, instance in enumerate(layout.instances):
            for low, high in instance.parts:
                boxes.append((low, high))
                owners.append(index)
                colors.append(instance.color)
        width, depth = layout.bounds
        margin = 0.5
        boxes.append((np.array([-margin, -0.1, -margin]), np.array([width + margin, 0.0, depth + margin])))
        owners.append(STRUCTURE["floor"])
        colors.append(floor_color)
        boxes.append((np.array([-margin, WALL_HEIGHT, -margin]),
                      np.array([width + margin, WALL_HEIGHT + 0.1, depth + margin])))
        owners.append(STRUCTURE["ceiling"])
        colors.append(ceiling_color)
        for low, high in wall_boxes(layout):
            boxes.append((low, high))
            owners.append(STRUCTURE["wall"])
            colors.append(wall_color)
        corners = np.stack([box_corners(low, high) for low, high in boxes])  # [K, 8, 3]
        triangles = corners[:, _BOX_TRIANGLES]  # [K, 12, 3, 3]
        self.triangles = triangles.reshape(-1, 3, 3).astype(np.float32)
        self.owner = np.repeat(np.array(owners, dtype=np.int16), 12)
        shade = np.tile(_FACE_SHADE, len(boxes))
        self.color = (np.repeat(np.array(colors, dtype=np.float32), 12, axis=0) * shade[:, None])
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self.scene, self.triangles)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """int64 [R] triangle hit first by each ray (-1: none)."""
        return self.scene.run(origins.astype(np.float32), directions.astype(np.float32))


def wall_boxes(layout: Layout):
    """One box per wall segment, outside the floor, ``WALL_THICKNESS`` thick."""
    out = []
    t = WALL_THICKNESS
    for (ax, az), (bx, bz) in layout.walls:
        x0, x1, z0, z1 = min(ax, bx), max(ax, bx), min(az, bz), max(az, bz)
        dx, dz = bx - ax, bz - az
        length = np.hypot(dx, dz)
        nx, nz = -dz / length, dx / length  # inward normal
        if abs(nx) > 0.5:  # wall along z; outside is -normal
            x0, x1 = (x0 - t, x0) if nx > 0 else (x0, x0 + t)
            z0, z1 = z0 - t, z1 + t
        else:
            z0, z1 = (z0 - t, z0) if nz > 0 else (z0, z0 + t)
            x0, x1 = x0 - t, x1 + t
        out.append((np.array([x0, -0.1, z0]), np.array([x1, WALL_HEIGHT + 0.1, z1])))
    return out


def camera_basis(rotation: float, horizon: float):
    """(right, up, forward) unit vectors of a camera, world frame."""
    r, h = np.deg2rad(rotation), np.deg2rad(horizon)
    forward = np.array([np.sin(r) * np.cos(h), -np.sin(h), np.cos(r) * np.cos(h)])
    right = np.array([np.cos(r), 0.0, -np.sin(r)])
    up = np.array([np.sin(r) * np.sin(h), np.cos(h), np.cos(r) * np.sin(h)])
    return right, up, forward


def pano_directions() -> np.ndarray:
    """float [PANO_ROWS * PANO_COLUMNS, 3] unit ray directions of the panorama (row-major)."""
    azimuth = np.deg2rad((np.arange(PANO_COLUMNS) + 0.5) * 360.0 / PANO_COLUMNS)
    elevation = np.deg2rad(PANO_TOP_DEG - (np.arange(PANO_ROWS) + 0.5) * PANO_STEP_DEG)
    e, a = np.meshgrid(elevation, azimuth, indexing="ij")
    return np.stack([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)], axis=-1).reshape(-1, 3)


def view_lookup(samples: int) -> np.ndarray:
    """int [len(ROTATIONS) * len(HORIZONS), samples, samples] pano index of each sample.

    View order: rotation-major, then horizon (the order of ``view_index``).
    """
    step = FRAME_SIZE / samples
    centres = (np.arange(samples) + 0.5) * step
    u, v = np.meshgrid(centres, centres, indexing="xy")  # [row v, column u]
    scale = np.tan(np.deg2rad(FOV_DEG / 2)) / (FRAME_SIZE / 2)
    x_cam, y_cam = (u - FRAME_SIZE / 2) * scale, -(v - FRAME_SIZE / 2) * scale
    out = np.empty((len(ROTATIONS) * len(HORIZONS), samples, samples), dtype=np.int64)
    shift_per_45 = PANO_COLUMNS // 8
    for h_index, horizon in enumerate(HORIZONS):
        right, up, forward = camera_basis(0.0, horizon)
        d = x_cam[..., None] * right + y_cam[..., None] * up + forward
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        azimuth = np.rad2deg(np.arctan2(d[..., 0], d[..., 2])) % 360.0
        elevation = np.rad2deg(np.arcsin(np.clip(d[..., 1], -1, 1)))
        column = np.floor(azimuth / (360.0 / PANO_COLUMNS)).astype(np.int64) % PANO_COLUMNS
        row = np.clip(np.floor((PANO_TOP_DEG - elevation) / PANO_STEP_DEG).astype(np.int64), 0, PANO_ROWS - 1)
        for r_index, rotation in enumerate(ROTATIONS):
            shifted = (column + shift_per_45 * (rotation // 45)) % PANO_COLUMNS
            out[r_index * len(HORIZONS) + h_index] = row * PANO_COLUMNS + shifted
    return out


def view_bases() -> np.ndarray:
    """float [V, 3, 3] rows (right, up, forward) per view, in ``view_lookup`` order."""
    return np.array([camera_basis(r, h) for r in ROTATIONS for h in HORIZONS])


class PointRenderer:
    """Renders the 16 views of every grid point of one layout."""

    def __init__(self, layout: Layout, mesh: SceneMesh):
        self.layout = layout
        self.mesh = mesh
        self.directions = pano_directions()
        self.id_lookup = view_lookup(ID_SAMPLES)
        self.frame_lookup = view_lookup(FRAME_PIXELS)
        self.bases = view_bases()
        self.num_instances = len(layout.instances)
        self.low = np.array([i.low for i in layout.instances])
        self.high = np.array([i.high for i in layout.instances])
        self.corners = np.stack([box_corners(lo, hi) for lo, hi in zip(self.low, self.high, strict=True)])
        centre = (self.low + self.high) / 2
        top = centre.copy()
        top[:, 1] = self.high[:, 1] - 0.25 * (self.high[:, 1] - self.low[:, 1])
        self.probes = np.stack([centre, top], axis=1)  # [I, 2, 3] points probed by direct rays
        num_views, samples = len(self.id_lookup), ID_SAMPLES
        self.sample_view = np.repeat(np.arange(num_views), samples * samples)
        self.sample_row = np.tile(np.repeat(np.arange(samples), samples), num_views)
        self.sample_col = np.tile(np.tile(np.arange(samples), samples), num_views)
        rgb = np.clip(mesh.color, 0, 255).astype(np.uint32)
        packed = rgb[:, 0] | (rgb[:, 1] << 8) | (rgb[:, 2] << 16)  # little-endian RGBA bytes
        self.packed_color = np.append(packed, np.uint32(0))  # index -1 (no hit) -> black
        self.owner = np.append(mesh.owner, np.int16(MISS))  # index -1 (no hit) -> MISS

    def render_point(self, x: float, z: float):
        """Detections and frames of the 16 views at grid point (x, z).

        Returns (boxes int32 [V, I, 4] with x1 < 0 where not detected, frames uint8
        [V, FRAME_PIXELS, FRAME_PIXELS, 3], horizontal distance float [I]).
        """
        eye = np.array([x, CAMERA_HEIGHT, z])
        owner, frames = self._cast_panorama(eye)
        counts, coarse = self._sampled_boxes(owner)
        exact, in_front = self._projected_boxes(eye)
        seen = counts > 0
        boxes = np.full((*counts.shape, 4), -1, dtype=np.int32)
        boxes[seen] = _tightened(exact, coarse)[seen].astype(np.int32)

        # small instances missed by the samples: direct rays to their probe points
        area = (exact[..., 2] - exact[..., 0]) * (exact[..., 3] - exact[..., 1])
        small = in_front & ~seen & (area < 2 * SAMPLE_PIXELS * SAMPLE_PIXELS)
        if small.any():
            views, instances = self._probed(eye, small)
            boxes[views, instances] = _round_out(*exact[views, instances].T).astype(np.int32)
        return boxes, frames, self._footprint_distance(x, z)

    def _cast_panorama(self, eye: np.ndarray):
        """(owner int16 [PANO_ROWS * PANO_COLUMNS] first hit per panorama ray, MISS for none;
        frames uint8 [V, FRAME_PIXELS, FRAME_PIXELS, 3]) seen from ``eye`` (metres)."""
        triangles = self.mesh.cast(np.broadcast_to(eye, self.directions.shape), self.directions)
        rgba = self.packed_color[triangles][self.frame_lookup].astype("<u4")
        frames = np.ascontiguousarray(rgba.view(np.uint8).reshape(*rgba.shape, 4)[..., :3])
        return self.owner[triangles], frames

    def _sampled_boxes(self, owner: np.ndarray):
        """(counts int64 [V, I] of id samples showing each instance; their bounding box int64
        [V, I, 4], pixels, widened by one sample and clipped to the frame, valid where counts > 0)."""
        num_views, n = len(self.id_lookup), self.num_instances
        ids = owner[self.id_lookup]  # [V, S, S]
        samples = ID_SAMPLES
        flat = ids.reshape(-1)
        mine = flat >= 0
        key = self.sample_view[mine] * n + flat[mine]
        rows = self.sample_row[mine]
        cols = self.sample_col[mine]
        counts = np.bincount(key, minlength=num_views * n).reshape(num_views, n)
        col_seen = np.zeros((num_views * n, samples), dtype=bool)
        row_seen = np.zeros((num_views * n, samples), dtype=bool)
        col_seen[key, cols] = True
        row_seen[key, rows] = True
        c0 = col_seen.argmax(1)
        c1 = samples - 1 - col_seen[:, ::-1].argmax(1)
        r0 = row_seen.argmax(1)
        r1 = samples - 1 - row_seen[:, ::-1].argmax(1)
        step = SAMPLE_PIXELS
        coarse = np.stack([(c0 - 1) * step, (r0 - 1) * step, (c1 + 2) * step, (r1 + 2) * step], axis=1)
        return counts, np.clip(coarse, 0, FRAME_SIZE).reshape(num_views, n, 4)

    def _projected_boxes(self, eye: np.ndarray):
        """(exact float64 [V, I, 4]: box of each instance's 8 projected corners, pixels clipped to
        the frame, the whole frame where a corner is not in front; in_front bool [V, I])."""
        rel = self.corners - eye  # [I, 8, 3]
        cam = np.einsum("vab,icb->vica", self.bases, rel)  # [V, I, 8, (x, y, z)]
        depth = cam[..., 2]
        in_front = (depth > MIN_DEPTH).all(axis=2)  # [V, I]
        safe = np.where(depth > MIN_DEPTH, depth, 1.0)
        u, v = _to_pixels(cam, safe)
        exact = np.stack([u.min(2), v.min(2), u.max(2), v.max(2)], axis=-1)
        exact = np.where(in_front[..., None], exact, np.array([0, 0, FRAME_SIZE, FRAME_SIZE]))
        return np.clip(exact, 0, FRAME_SIZE), in_front

    def _probed(self, eye: np.ndarray, small: np.ndarray):
        """(views, instances) int64 [K]: the ``small`` [V, I] pairs where a direct ray from ``eye``
        hits the instance's centre or top probe first and that probe lies in the view's frame."""
        candidates = np.flatnonzero(small.any(axis=0))
        targets = self.probes[candidates].reshape(-1, 3)
        direction = targets - eye
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        hit = self.mesh.cast(np.broadcast_to(eye, direction.shape), direction)
        hit_owner = np.where(hit >= 0, self.mesh.owner[np.maximum(hit, 0)], MISS).reshape(-1, 2)
        probe_ok = hit_owner == candidates[:, None]  # [C, 2]
        probe_rel = self.probes[candidates] - eye  # [C, 2, 3]
        pcam = np.einsum("vab,cpb->vcpa", self.bases, probe_rel)
        pdepth = np.where(pcam[..., 2] > MIN_DEPTH, pcam[..., 2], np.nan)
        pu, pv = _to_pixels(pcam, pdepth)
        in_frame = (pu >= 0) & (pu < FRAME_SIZE) & (pv >= 0) & (pv < FRAME_SIZE)
        found = (in_frame & probe_ok[None]).any(axis=2) & small[:, candidates]  # [V, C]
        views, which = np.nonzero(found)
        return views, candidates[which]

    def _footprint_distance(self, x: float, z: float) -> np.ndarray:
        """float64 [I]: horizontal distance (metres) from (x, z) to the nearest point of each footprint."""
        dx = np.maximum(np.maximum(self.low[:, 0] - x, x - self.high[:, 0]), 0.0)
        dz = np.maximum(np.maximum(self.low[:, 2] - z, z - self.high[:, 2]), 0.0)
        return np.hypot(dx, dz)


def _to_pixels(cam: np.ndarray, depth: np.ndarray):
    """(u, v) float pixels of camera-frame points ``cam`` [..., 3] at ``depth`` [...] (u right, v down)."""
    half = FRAME_SIZE / 2
    return half + half * cam[..., 0] / depth, half - half * cam[..., 1] / depth


def _round_out(x1, y1, x2, y2) -> np.ndarray:
    """float [..., 4]: the box (x1, y1, x2, y2) with its corners rounded outwards to whole pixels."""
    return np.stack([np.floor(x1), np.floor(y1), np.ceil(x2), np.ceil(y2)], axis=-1)


def _tightened(exact: np.ndarray, coarse: np.ndarray) -> np.ndarray:
    """float64 [V, I, 4]: the exact box [V, I, 4] cut to the sampled box [V, I, 4], rounded
    outwards (pixels); the sampled box where the cut is empty."""
    x1 = np.maximum(exact[..., 0], coarse[..., 0])
    y1 = np.maximum(exact[..., 1], coarse[..., 1])
    x2 = np.minimum(exact[..., 2], coarse[..., 2])
    y2 = np.minimum(exact[..., 3], coarse[..., 3])
    refined = _round_out(x1, y1, x2, y2)
    ok = (refined[..., 2] >= refined[..., 0]) & (refined[..., 3] >= refined[..., 1])
    return np.where(ok[..., None], refined, coarse)


FEATURE_BLOCK = 4  # frames are averaged over 4x4 pixel blocks before the statistics


def frame_features(frames: np.ndarray, cells: int = 4) -> np.ndarray:
    """float32 [N, cells * cells * 16]: statistics per spatial cell of RGB frames [N, H, W, 3].

    The frame is first averaged over ``FEATURE_BLOCK`` squared pixel blocks (a 16 x 16
    image for 64 x 64 frames). Per cell (row-major), 16 values: mean and standard
    deviation of R, G, B (0-1) over the cell's blocks, mean absolute horizontal and
    vertical luminance difference between neighbouring blocks, and an 8-bin histogram of
    the block colours quantised to one bit per channel (shares of the cell's blocks).
    """
    n, height, width, _ = frames.shape
    b = FEATURE_BLOCK
    hb, wb = height // b, width // b
    blocks = frames[:, :hb * b, :wb * b].reshape(n, hb, b, wb * b, 3).sum(axis=2, dtype=np.float32)
    blocks = blocks.reshape(n, hb, wb, b * 3)
    blocks = sum(blocks[..., 3 * k:3 * k + 3] for k in range(b)) / (255.0 * b * b)  # [N, hb, wb, 3]
    ch, cw = hb // cells, wb // cells
    blocks = blocks[:, :ch * cells, :cw * cells]
    luminance = blocks @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    gx = np.zeros_like(luminance)
    gy = np.zeros_like(luminance)
    gx[:, :, 1:] = np.abs(np.diff(luminance, axis=2))
    gy[:, 1:, :] = np.abs(np.diff(luminance, axis=1))
    bits = blocks >= 0.5
    bins = bits[..., 0] * 4 + bits[..., 1] * 2 + bits[..., 2]
    histogram = (bins[..., None] == np.arange(8)).astype(np.float32)
    stack = np.concatenate([blocks, blocks * blocks, gx[..., None], gy[..., None], histogram], axis=-1)
    pooled = stack.reshape(n, cells, ch, cells * cw * 16).sum(axis=2)
    pooled = pooled.reshape(n, cells, cells, cw, 16).sum(axis=3) / (ch * cw)
    mean, square = pooled[..., 0:3], pooled[..., 3:6]
    std = np.sqrt(np.maximum(square - mean * mean, 0.0))
    out = np.concatenate([mean, std, pooled[..., 6:]], axis=-1)
    return out.reshape(n, -1).astype(np.float32)
