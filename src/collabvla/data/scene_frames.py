"""Labelled frames of new scenes for the conv reader's keypoint loss (our addition; ``DataConfig.keypoint_scenes``).

The action expert's conv reader learns where the subgoal's item is (L_kp, ``LossWeights.keypoints``) from the
demos' frames, which show the gripper low only over the item and only the scenes collected; on the states a
trained policy visits (the arm beside the item or in front of it) and on new scenes it lands far from the item
(docs/benchmark.md, "The reader on the states the policy visits"). ``collabvla scene-frames``
(``sim.scene_frames``) renders frames of new scenes with the arm driven around the first subgoal's item, with
keypoint labels from simulator state (the projected boxes' centres, ``keypoint_targets.box_centre``, as the
demos' labels); stage 1 adds ``DataConfig.keypoint_scene_frames`` of them to every sample, and they train only
L_kp: they have no action to imitate.

File format (``.npz``): ``images`` (N, S, S, 3) uint8, ``item`` and ``target`` (N, 3) rows ``[x, y, visible]`` in
[-1, 1] image coordinates, ``instruction`` (N,) strings (what the goal reader reads); ``others`` and ``family``
may be there too and are not read.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from collabvla.data.augment import random_shift_moved
from collabvla.prompts import reader_goal

KEYS = ("images", "item", "target", "instruction")


@dataclass(frozen=True)
class SceneFrames:
    """Frames (N, S, S, 3) uint8, their keypoint targets (N, 2, 3) (rows: item, target), their instructions."""

    images: np.ndarray
    targets: np.ndarray
    instructions: np.ndarray

    def __len__(self) -> int:
        return len(self.images)

    def draw(self, count: int, max_shift: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``count`` random frames (torch's global generator, like the extra action frames), each shifted by up to
        ``max_shift`` pixels with its targets: images (M, S, S, 3), targets (M, 2, 3), goal-reader texts (M,)."""
        images, targets, goals = [], [], []
        size = float(self.images.shape[1])
        for i in torch.randint(0, len(self), (count,)).tolist():
            (image,), (down, right) = random_shift_moved([self.images[i]], max_shift)
            target = self.targets[i].copy()
            target[:, 0] += 2 * right / size * target[:, 2]
            target[:, 1] += 2 * down / size * target[:, 2]
            images.append(image)
            targets.append(target)
            goals.append(reader_goal(str(self.instructions[i]), None, None))
        return np.stack(images), np.stack(targets).astype(np.float32), np.array(goals, dtype=object)


def load_scene_frames(paths: Sequence[str | Path], image_size: int) -> SceneFrames:
    """The frames of every ``.npz`` of ``paths`` together; ``ValueError`` naming the file for a missing key, a
    frame size other than ``image_size``, or no frame at all."""
    images, targets, instructions = [], [], []
    for path in paths:
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"{path}: no such scene-frames file (`collabvla scene-frames` writes them)")
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in KEYS if k not in data]
            if missing:
                raise ValueError(f"{path}: not a scene-frames file, missing {missing}")
            image = data["images"]
            if image.ndim != 4 or image.shape[1:] != (image_size, image_size, 3) or image.dtype != np.uint8:
                raise ValueError(f"{path}: images must be (N, {image_size}, {image_size}, 3) uint8 (the model's "
                                 f"image_size), got {image.shape} {image.dtype}")
            n = len(image)
            pair = np.stack([data["item"], data["target"]], axis=1).astype(np.float32)
            if pair.shape != (n, 2, 3) or len(data["instruction"]) != n:
                raise ValueError(f"{path}: item / target must be (N, 3) and instruction (N,) for its {n} images")
            images.append(image)
            targets.append(pair)
            instructions.append(data["instruction"].astype(str))
    if not images or not sum(len(i) for i in images):
        raise ValueError(f"{', '.join(map(str, paths)) or 'no path'}: no scene frame")
    return SceneFrames(np.concatenate(images), np.concatenate(targets), np.concatenate(instructions))
