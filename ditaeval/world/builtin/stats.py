"""Realism statistics of scenes (``world compare``): small pure functions over Scenes.

Every statistic is computed the same way for built-in and real scenes; pooled over a
list of scenes where several are given.
"""

from __future__ import annotations

import numpy as np

from ditaeval.world.classes import CLASS_INDEX, ROOM_TARGETS
from ditaeval.world.episodes import optimal_lengths, valid_starts
from ditaeval.world.scene import Scene


def out_degree(scene: Scene) -> np.ndarray:
    """int [S]: number of movement actions (of 5) that change the state."""
    return (scene.next_state[:, :5] != np.arange(scene.num_states)[:, None]).sum(axis=1)


def more_types_than_visible(scene: Scene) -> np.ndarray:
    """bool [S]: objects_bb lists more types than the visible map holds in the state."""
    return scene.detected.sum(axis=1) > scene.visible_class.sum(axis=1)


def box_areas(scene: Scene, klass: int) -> tuple[np.ndarray, np.ndarray]:
    """(areas of the class's boxes in states where the class is visible, areas elsewhere), px^2."""
    mine = scene.box_class == klass
    boxes = scene.box_xyxy[mine].astype(np.int64)
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    visible = scene.visible_class[scene.box_state[mine], klass]
    return areas[visible], areas[~visible]


def start_lengths(scene: Scene, klass: int) -> np.ndarray:
    """Optimal lengths L of every valid episode start for a target class."""
    return optimal_lengths(scene, klass)[valid_starts(scene, klass)]


def _median(values: list[np.ndarray]) -> float | None:
    joined = np.concatenate(values) if values else np.zeros(0)
    return float(np.median(joined)) if len(joined) else None


def realism(scenes: list[Scene]) -> dict:
    """Statistics pooled over scenes of one room type.

    Keys: scenes, reachable_points and states (mean per scene), out_degree (share of
    states per out-degree), share_more_types_than_visible, and per target
    visible_median_area, not_visible_median_area, area_ratio, share_L_ge_5, mean_L,
    starts (episode starts pooled).
    """
    room = scenes[0].room
    degrees = np.concatenate([out_degree(s) for s in scenes])
    more = np.concatenate([more_types_than_visible(s) for s in scenes])
    histogram = np.bincount(degrees, minlength=6)
    targets = {}
    for target in ROOM_TARGETS[room]:
        klass = CLASS_INDEX[target]
        visible, hidden, lengths = [], [], []
        for scene in scenes:
            a, b = box_areas(scene, klass)
            visible.append(a)
            hidden.append(b)
            lengths.append(start_lengths(scene, klass))
        lengths_all = np.concatenate(lengths)
        vis_median, hid_median = _median(visible), _median(hidden)
        targets[target] = {
            "visible_median_area": vis_median,
            "not_visible_median_area": hid_median,
            "area_ratio": (round(vis_median / hid_median, 3)
                           if vis_median is not None and hid_median else None),
            "starts": int(len(lengths_all)),
            "share_L_ge_5": round(float((lengths_all >= 5).mean()), 4) if len(lengths_all) else None,
            "mean_L": round(float(lengths_all.mean()), 3) if len(lengths_all) else None,
        }
    return {
        "room": room, "scenes": len(scenes),
        "reachable_points": round(float(np.mean([len(s.grid_xyz) for s in scenes])), 1),
        "states": round(float(np.mean([s.num_states for s in scenes])), 1),
        "out_degree": {str(d): round(float(histogram[d] / len(degrees)), 4)
                       for d in range(6) if histogram[d]},
        "share_more_types_than_visible": round(float(more.mean()), 4),
        "targets": targets,
    }
