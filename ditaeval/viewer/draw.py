"""Drawing a scene and an episode into a viser scene (the 3D half of the viewer).

AI2-THOR coordinates are x right, y up, z forward (metres); viser's are right-handed with
+z up. A THOR point (x, y, z) is drawn at (x, z, y), so a view from above shows x to the
right and THOR's z up the screen, as the top-down maps of the original data.

Scene node names: ``/scene/...`` (room, instances, grid: redrawn when the scene or the
target changes), ``/episode/...`` (trajectory, markers, shortest path, goal states: redrawn
per episode) and ``/agent`` (the camera frustum of the current step). The caller adds
``/scene`` and ``/episode`` as frames and removes a frame to clear its subtree.
"""

from __future__ import annotations

import colorsys
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ditaeval.viewer.episode import EpisodeTrack
from ditaeval.world.classes import CLASSES
from ditaeval.world.scene import Scene

# Offline data has no geometry: instances are drawn as small cubes at the position in their
# id, and the camera uses AI2-THOR's defaults (90 degree field of view).
INSTANCE_CUBE_M = 0.15
DEFAULT_FOV_DEG = 90.0
DEFAULT_CAMERA_HEIGHT_M = 1.5
FLOOR_OFFSET_M = 0.01  # grid points and lines float above the floor so they are not z-fighting
PATH_HEIGHT_M = 0.06

TARGET_COLOR = (255, 190, 0)
GRID_COLOR = (150, 150, 150)
GOAL_COLOR = (40, 170, 60)
TRAJECTORY_START_COLOR = np.array([40, 90, 230])
TRAJECTORY_END_COLOR = np.array([220, 40, 60])
SHORTEST_PATH_COLOR = (40, 170, 60)
MARKER_COLORS = {"S": (40, 90, 230), "E": (220, 40, 60), "R": (150, 60, 200)}
AGENT_COLOR = (20, 20, 20)


def to_viser(xyz) -> np.ndarray:
    """THOR (x, y, z) -> viser (x, z, y); works on [..., 3] arrays."""
    xyz = np.asarray(xyz, dtype=np.float64)
    return xyz[..., [0, 2, 1]]


def class_color(class_index: int) -> tuple[int, int, int]:
    """A fixed colour per class: hues spaced by the golden ratio, so neighbouring class
    indices differ clearly; grey for types outside the 101 classes."""
    if class_index < 0:
        return (128, 128, 128)
    hue = (class_index * 0.618033988749895) % 1.0
    red, green, blue = colorsys.hsv_to_rgb(hue, 0.55, 0.85)
    return (int(round(255 * red)), int(round(255 * green)), int(round(255 * blue)))


def yaw_wxyz(yaw_deg: float) -> tuple[float, float, float, float]:
    """Quaternion of a THOR yaw (clockwise seen from above) as a rotation about viser's +z."""
    half = math.radians(-yaw_deg) / 2
    return (math.cos(half), 0.0, 0.0, math.sin(half))


def camera_wxyz(rotation_deg: float, horizon_deg: float) -> np.ndarray:
    """Orientation of the agent's camera in viser's OpenCV convention (+z forward, +y down).

    THOR rotation r faces (sin r, cos r) in (x, z); horizon h looks h degrees down.
    """
    import viser.transforms as vtf

    r, h = math.radians(rotation_deg), math.radians(horizon_deg)
    forward = np.array([math.sin(r) * math.cos(h), math.cos(r) * math.cos(h), -math.sin(h)])
    right = np.array([math.cos(r), -math.sin(r), 0.0])
    down = np.cross(forward, right)
    return vtf.SO3.from_matrix(np.stack([right, down, forward], axis=1)).wxyz


@dataclass
class Camera:
    fov_deg: float
    height_m: float


def read_geometry(folder: Path | None) -> dict | None:
    """The scene's geometry.json (built-in world), or None for offline data without one."""
    if folder is None or not (Path(folder) / "geometry.json").is_file():
        return None
    return json.loads((Path(folder) / "geometry.json").read_text(encoding="utf-8"))


def scene_camera(geometry: dict | None) -> Camera:
    camera = (geometry or {}).get("camera", {})
    return Camera(fov_deg=float(camera.get("fov_deg", DEFAULT_FOV_DEG)),
                  height_m=float(camera.get("height_m", DEFAULT_CAMERA_HEIGHT_M)))


def floor_triangles(outline: np.ndarray) -> np.ndarray:
    """Triangles (int [K, 3]) covering a simple polygon given counter-clockwise as [V, 2].

    A fan from a vertex that sees the whole polygon (it lies left of every edge): exact for
    the convex and L-shaped rooms of the built-in world, and cheap. Other polygons fall back
    to a Delaunay triangulation of the vertices, keeping triangles whose centroid is inside.
    """
    count = len(outline)
    edges = np.roll(outline, -1, axis=0) - outline
    for apex in range(count):
        offset = outline[apex] - outline
        if np.all(edges[:, 0] * offset[:, 1] - edges[:, 1] * offset[:, 0] >= -1e-9):
            return np.array([(apex, (apex + i) % count, (apex + i + 1) % count) for i in range(1, count - 1)])
    import matplotlib.path
    import matplotlib.tri

    triangles = matplotlib.tri.Triangulation(outline[:, 0], outline[:, 1]).triangles
    inside = matplotlib.path.Path(outline).contains_points(outline[triangles].mean(axis=1))
    return triangles[inside]


def draw_room(server, geometry: dict) -> None:
    """Floor polygon and walls of a scene with geometry."""
    outline = np.asarray(geometry["outline"], dtype=np.float64)
    vertices = np.column_stack([outline, np.zeros(len(outline))])
    server.scene.add_mesh_simple("/scene/floor", vertices=vertices.astype(np.float32),
                                 faces=floor_triangles(outline).astype(np.uint32),
                                 color=(225, 220, 210), side="front", flat_shading=True)
    height = float(geometry.get("wall_height", 2.5))
    for index, wall in enumerate(geometry.get("walls", [])):
        start, end = np.asarray(wall["start"], float), np.asarray(wall["end"], float)
        delta = end - start
        length = float(np.hypot(*delta))
        angle = math.atan2(delta[1], delta[0])
        middle = (start + end) / 2
        server.scene.add_box(f"/scene/walls/{index}", color=(190, 190, 200),
                             dimensions=(length, float(wall.get("thickness", 0.1)), height),
                             wxyz=(math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)),
                             position=(middle[0], middle[1], height / 2), opacity=0.35)


def draw_scene(server, scene: Scene, geometry: dict | None, target_class: int) -> tuple[list, object]:
    """Room, instances (target highlighted), reachable grid.

    Instances are boxes coloured by class: the built-in world's geometry gives each class the
    colour its frames are rendered with; offline data gets ``class_color``.

    Returns the label handles of the non-target instances and the grid's point cloud (both
    toggled by the GUI); the target's labels are part of its highlight and always shown.
    """
    if geometry is not None:
        draw_room(server, geometry)
    else:
        lo, hi = scene.grid_xyz[:, [0, 2]].min(axis=0), scene.grid_xyz[:, [0, 2]].max(axis=0)
        middle, size = (lo + hi) / 2, hi - lo + 1.0
        server.scene.add_grid("/scene/floor", width=float(size[0]), height=float(size[1]), plane="xy",
                              cell_size=0.25, section_size=1.0, position=(middle[0], middle[1], 0.0))
    labels = []
    instances = geometry["instances"] if geometry is not None else [
        {"object_id": oid, "type": oid.split("|")[0], "center": xyz.tolist(), "size": [INSTANCE_CUBE_M] * 3,
         "yaw_deg": 0.0} for oid, xyz in zip(scene.object_ids, scene.instance_xyz, strict=True)]
    class_of = {oid: int(c) for oid, c in zip(scene.object_ids, scene.instance_class, strict=True)}
    for index, instance in enumerate(instances):
        klass = class_of.get(instance["object_id"], CLASSES.index(instance["type"])
                             if instance["type"] in CLASSES else -1)
        is_target = klass == target_class
        size = to_viser(instance["size"])
        center = to_viser(instance["center"])
        wxyz = yaw_wxyz(float(instance.get("yaw_deg", 0.0)))
        name = f"/scene/instances/{index}"
        color = tuple(instance["color"]) if "color" in instance else class_color(klass)  # built-in: frame colours
        server.scene.add_box(name, color=TARGET_COLOR if is_target else color,
                             dimensions=tuple(size), wxyz=wxyz, position=tuple(center),
                             opacity=None if is_target else 0.7)
        if is_target:
            server.scene.add_box(f"{name}/outline", color=(0, 0, 0), dimensions=tuple(size + 0.06),
                                 wireframe=True)
        label = server.scene.add_label(f"/scene/labels/{index}", instance["type"],
                                       position=tuple(center + [0, 0, size[2] / 2 + 0.05]),
                                       font_screen_scale=1.2 if is_target else 0.8, visible=is_target)
        if not is_target:
            labels.append(label)
    grid = to_viser(scene.grid_xyz)
    grid[:, 2] = FLOOR_OFFSET_M
    cloud = server.scene.add_point_cloud("/scene/grid", points=grid.astype(np.float32), colors=GRID_COLOR,
                                         point_size=0.05, point_shape="circle")
    return labels, cloud


def draw_goals(server, scene: Scene, track: EpisodeTrack):
    """Goal states of the episode's target: a point per goal position, a tick per goal heading."""
    goal_grid = np.unique(scene.state_grid[track.goals])
    points = to_viser(scene.grid_xyz[goal_grid])
    points[:, 2] = 2 * FLOOR_OFFSET_M
    cloud = server.scene.add_point_cloud("/episode/goals/positions", points=points.astype(np.float32),
                                         colors=GOAL_COLOR, point_size=0.09, point_shape="circle")
    radians = np.deg2rad(scene.state_rotation[track.goals].astype(np.float64))
    starts = to_viser(scene.grid_xyz[scene.state_grid[track.goals]])
    starts[:, 2] = 2 * FLOOR_OFFSET_M
    ends = starts + 0.12 * np.column_stack([np.sin(radians), np.cos(radians), np.zeros(len(radians))])
    ticks = server.scene.add_line_segments("/episode/goals/headings",
                                           points=np.stack([starts, ends], axis=1).astype(np.float32),
                                           colors=GOAL_COLOR, thickness=0.015)
    return [cloud, ticks]


def state_points(scene: Scene, states, height: float = PATH_HEIGHT_M) -> np.ndarray:
    """Viser positions [K, 3] of the grid points of some states, ``height`` above the floor."""
    points = to_viser(scene.grid_xyz[scene.state_grid[np.asarray(states, dtype=np.int64)]])
    points[:, 2] = height
    return points


def polyline(points: np.ndarray) -> np.ndarray:
    """[K, 3] points -> [K - 1, 2, 3] segments, dropping zero-length ones (turns in place)."""
    segments = np.stack([points[:-1], points[1:]], axis=1)
    return segments[np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1) > 1e-6]


@dataclass
class EpisodeNodes:
    marker_labels: list
    goal_nodes: list
    shortest_path: object | None


def draw_episode(server, scene: Scene, track: EpisodeTrack) -> EpisodeNodes:
    """Trajectory polyline (blue at the start to red at the end), shortest path, S/E/R markers."""
    points = state_points(scene, track.states)
    segments = polyline(points)
    if len(segments):
        fraction = np.linspace(0.0, 1.0, len(segments))[:, None, None]
        colors = (TRAJECTORY_START_COLOR * (1 - fraction) + TRAJECTORY_END_COLOR * fraction)
        colors = np.repeat(colors, 2, axis=1).astype(np.uint8)
        server.scene.add_line_segments("/episode/trajectory", points=segments.astype(np.float32),
                                       colors=colors, thickness=0.04)
    shortest = None
    if len(track.shortest_path) > 1:
        path = polyline(state_points(scene, track.shortest_path, height=PATH_HEIGHT_M / 2))
        if len(path):
            shortest = server.scene.add_line_segments("/episode/shortest_path", points=path.astype(np.float32),
                                                      colors=SHORTEST_PATH_COLOR, thickness=0.025)
    labels = []
    offsets: dict[tuple[float, float], int] = {}
    for index, marker in enumerate(track.markers):
        position = state_points(scene, [marker.state], height=0.15)[0]
        stack = offsets.get((round(position[0], 2), round(position[1], 2)), 0)
        offsets[(round(position[0], 2), round(position[1], 2))] = stack + 1
        color = MARKER_COLORS[marker.label]
        server.scene.add_icosphere(f"/episode/markers/{index}", radius=0.09, color=color,
                                   position=tuple(position))
        labels.append(server.scene.add_label(f"/episode/marker_labels/{index}", marker.label,
                                             position=tuple(position + [0, 0, 0.2 + 0.25 * stack]),
                                             font_screen_scale=2.0, anchor="bottom-center"))
    return EpisodeNodes(marker_labels=labels, goal_nodes=draw_goals(server, scene, track),
                        shortest_path=shortest)


def agent_pose(scene: Scene, state: int, camera: Camera) -> tuple[np.ndarray, tuple[float, ...]]:
    """Viser position and orientation of the agent's camera at a state."""
    position = state_points(scene, [state], height=camera.height_m)[0]
    return camera_wxyz(float(scene.state_rotation[state]), float(scene.state_horizon[state])), tuple(position)


def draw_agent(server, scene: Scene, state: int, camera: Camera):
    """The agent as a camera frustum (square image, the scene's field of view)."""
    wxyz, position = agent_pose(scene, state, camera)
    return server.scene.add_camera_frustum("/agent", fov=math.radians(camera.fov_deg), aspect=1.0, scale=0.35,
                                           color=AGENT_COLOR, wxyz=wxyz, position=position, thickness=0.02)


def frame_camera(server, scene: Scene) -> None:
    """Point the initial camera of new browsers at the scene, from above and to the south."""
    grid = to_viser(scene.grid_xyz)
    middle = (grid.min(axis=0) + grid.max(axis=0)) / 2
    extent = float(np.max(grid.max(axis=0) - grid.min(axis=0)))
    middle[2] = 0.0
    server.initial_camera.look_at = tuple(middle)
    server.initial_camera.position = tuple(middle + np.array([0.0, -0.6 * extent - 0.5, 0.9 * extent + 1.5]))
    server.initial_camera.up = (0.0, 0.0, 1.0)
