"""Random-shift image augmentation for the imitation rows (ours; the paper is silent on augmentation).

A behaviour-cloned policy trained on a few dozen demos per task memorises the frames it saw; shifting each
training image by a few pixels (pad by edge replication, crop back at a random offset: DrQ's random shift, the
random crop of Chi et al.'s diffusion policy) makes it read where things are *relative to each other* (the
gripper and the object it must grasp) rather than remember whole frames. The [PAST] and [NOW] frames of a
sample get the same shift, so the motion between them is kept; goal images are left alone. Only the training
split is shifted (``DataConfig.image_shift`` pixels at most, 0: off), so held-out checks see true frames.
"""

from __future__ import annotations

import numpy as np
import torch


def random_shift(images: list[np.ndarray | None], max_shift: int) -> list[np.ndarray | None]:
    """The same random shift of up to ``max_shift`` pixels (each axis) applied to every image (None kept).

    The offset is drawn from torch's global generator, so a seeded training run draws the same shifts.
    """
    return random_shift_moved(images, max_shift)[0]


def random_shift_moved(
    images: list[np.ndarray | None], max_shift: int
) -> tuple[list[np.ndarray | None], tuple[int, int]]:
    """``random_shift``, and how far it moved the content: (down, right) pixels ((0, 0) when off)."""
    if max_shift <= 0:
        return images, (0, 0)
    dy, dx = draw_shift(max_shift)
    return [None if im is None else _shift(im, dy, dx, max_shift) for im in images], (max_shift - dy, max_shift - dx)


def draw_shift(max_shift: int) -> tuple[int, int]:
    """A crop offset (dy, dx), each in [0, 2 * max_shift], from torch's global generator."""
    dy, dx = (int(v) for v in torch.randint(0, 2 * max_shift + 1, (2,)))
    return dy, dx


def _shift(image: np.ndarray, dy: int, dx: int, pad: int) -> np.ndarray:
    h, w = image.shape[:2]
    padded = np.pad(image, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
    return np.ascontiguousarray(padded[dy : dy + h, dx : dx + w])
