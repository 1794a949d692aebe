"""Where the conv reader's first keypoints should land (our addition; ``LossWeights.keypoints``).

The action expert's conv reader (``collabvla.model.observation_encoder``) turns the [NOW] frame into soft-argmax
keypoints. Learnt from L_diff alone it needs ~200k frames to find the object it must grasp (docs/benchmark.md).
With the object's position as a label it finds it in a few thousand steps: ``subgoal_keypoints`` gives, per
demo frame, the image-plane centres of the frame's current subgoal's object and target (the boxes the
collection recorded from simulator state), which keypoints 0 and 1 are pulled towards
(``collabvla.model.observation_encoder.keypoint_loss``).
These are the demo's own subgoal, the plan its actions carry out: the same information its action labels hold.
Until an ambiguous demo's human has answered, the frame cannot say which of the candidates the subgoal means, so
the row of a candidate is not a label there (``visible`` 0); the goal reader (``ActionExpertConfig.goal_reader``)
learns to find the named one from the frames after the answer.
"""

from __future__ import annotations

import numpy as np

from collabvla.data.demos import Demo
from collabvla.data.rationales import hides_answer

KEYPOINT_TARGETS = ("object", "target")  # the subgoal fields keypoints 0 and 1 locate


def box_centre(box: tuple[int, int, int, int], size: float, shift: tuple[int, int] = (0, 0)) -> tuple[float, float]:
    """The centre (x, y) in [-1, 1] image coordinates (the soft-argmax's) of a pixel box ``(x0, y0, x1, y1)`` of
    a ``size``-pixel image, moved by ``shift`` = (down, right) pixels."""
    x0, y0, x1, y1 = box
    return (x0 + x1 + 2 * shift[1]) / size - 1, (y0 + y1 + 2 * shift[0]) / size - 1


def subgoal_keypoints(demo: Demo, t: int, shift: tuple[int, int] = (0, 0), wrist: bool = False) -> np.ndarray:
    """(2, 3) rows ``[x, y, visible]``: the centres of frame ``t``'s subgoal object and target in [-1, 1] image
    coordinates (the soft-argmax's), moved by ``shift`` = (down, right) pixels; rows of an object that is not in
    view, that the subgoal does not name, of one of an ambiguity's candidates before the human's answer, or of a
    demo without recorded boxes are zeros (``visible`` 0). ``wrist``: in the wrist camera's frame
    (``Demo.wrist_boxes``), the labels of the wrist reader's first keypoints (``LossWeights.wrist_keypoints``)."""
    out = np.zeros((len(KEYPOINT_TARGETS), 3), np.float32)
    subgoal, size = demo.subgoal(t) or {}, float(demo.frames.shape[1])
    per_frame = demo.wrist_boxes if wrist else demo.boxes
    boxes = per_frame[t] if per_frame else {}
    unknown = set((demo.ambiguity or {}).get("candidates") or ()) if hides_answer(demo, t) else set()
    for row, field in enumerate(KEYPOINT_TARGETS):
        name = subgoal.get(field)
        box = boxes.get(name) if name and name not in unknown else None
        if box is None:
            continue
        out[row] = [*box_centre(box, size, shift), 1.0]
    return out

