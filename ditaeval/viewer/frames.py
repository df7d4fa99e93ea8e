"""The egocentric frame of a state with its detected boxes drawn (built-in world).

The built-in world writes ``frames.hdf5`` (state key -> uint8 [H, W, 3] RGB) beside the
offline files; ``objects_bb`` boxes are pixels of a 300x300 frame and are scaled to the
shown size. Offline data of AI2-THOR has no frames: ``FrameSource.available`` is False.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ditaeval.world.classes import CLASSES
from ditaeval.world.scene import FRAME_SIZE, Scene

SHOWN_PIXELS = 240
TARGET_BOX_COLOR = (255, 190, 0)
OTHER_BOX_COLOR = (255, 255, 255)


class FrameSource:
    """Frames of one scene folder, read lazily."""

    def __init__(self, folder: Path | None):
        self.path = None if folder is None else Path(folder) / "frames.hdf5"
        self._file = None

    @property
    def available(self) -> bool:
        return self.path is not None and self.path.is_file()

    def frame(self, key: str) -> np.ndarray:
        """uint8 [H, W, 3] of one state key."""
        if self._file is None:
            import h5py

            self._file = h5py.File(self.path, "r")
        return np.asarray(self._file[key], dtype=np.uint8)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def annotated_frame(frame: np.ndarray, boxes: dict[int, np.ndarray], target_class: int,
                    size: int = SHOWN_PIXELS) -> np.ndarray:
    """The frame scaled to ``size`` x ``size`` (nearest) with every box drawn, the target's thicker.

    frame: uint8 [H, W, 3]; boxes: class index -> int [k, 4] xyxy on the 300x300 frame.
    Returns uint8 [size, size, 3].
    """
    from PIL import Image, ImageDraw

    image = Image.fromarray(np.ascontiguousarray(frame[..., :3])).resize((size, size), Image.NEAREST)
    draw = ImageDraw.Draw(image)
    scale = size / FRAME_SIZE
    for klass in sorted(boxes, key=lambda c: c == target_class):  # the target's boxes on top
        is_target = klass == target_class
        for x1, y1, x2, y2 in np.asarray(boxes[klass], dtype=np.float64).tolist():
            rectangle = [x1 * scale, y1 * scale, max(x2 * scale, x1 * scale + 1), max(y2 * scale, y1 * scale + 1)]
            draw.rectangle(rectangle, outline=TARGET_BOX_COLOR if is_target else OTHER_BOX_COLOR,
                           width=3 if is_target else 1)
            if is_target:
                draw.text((rectangle[0] + 3, rectangle[1] + 2), CLASSES[klass], fill=TARGET_BOX_COLOR)
    return np.asarray(image)


def state_frame(source: FrameSource, scene: Scene, state: int, target_class: int) -> np.ndarray | None:
    """The annotated frame of a state, or None when the data has no frames."""
    if not source.available:
        return None
    return annotated_frame(source.frame(scene.state_keys[state]), scene.boxes_of(state), target_class)
