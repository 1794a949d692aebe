"""Synthetic ``EpisodeRecord``s for tests and format checks (no simulator needed).

Smooth frames with a moving coloured box, random proprio/actions, plans, an ask event, object boxes and a
script dict; with ``wrist_camera=True`` also a wrist camera frame per step (another pattern, drawn without the
random generator, so the rest of the record is the same as without it).
"""

from __future__ import annotations

import numpy as np

from collabvla.sim.episode import EpisodeRecord, StepRecord


def make_record(
    seed: int = 0,
    length: int = 12,
    image_size: int = 32,
    proprio_dim: int = 9,
    action_dim: int = 7,
    task: str = "put_carrot_on_plate",
    variant: str = "ambiguous",
    success: bool = True,
    instruction: str | None = None,
    wrist_camera: bool = False,
) -> EpisodeRecord:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:image_size, 0:image_size]
    background = np.stack([xx * 4, yy * 5, (xx + yy) * 2], -1).astype(np.uint8)
    colour = rng.integers(0, 256, 3, dtype=np.uint8)
    ask_at = length // 2
    steps = []
    for t in range(length):
        image = background.copy()
        x0 = (t * 2 + seed) % (image_size - 6)
        image[8:14, x0 : x0 + 6] = colour
        wrist = None
        if wrist_camera:  # the gripper's view: the box large and sliding the other way over a flipped background
            wrist = background[::-1].copy()
            w0 = image_size - 12 - (t + seed) % (image_size - 12)
            wrist[image_size // 2 - 6 : image_size // 2 + 6, w0 : w0 + 12] = 255 - colour
        steps.append(
            StepRecord(
                image=image,
                proprio=rng.normal(size=proprio_dim).astype(np.float32),
                action=rng.uniform(-1, 1, size=action_dim).astype(np.float32),
                plan="pick up the carrot" if t < ask_at else "place it on the blue plate",
                subgoal_index=0 if t < ask_at else 1,
                ask=t == ask_at,
                question="Which plate, the blue or the red one?" if t == ask_at else None,
                answer="the blue one" if t == ask_at else None,
                object_boxes={"carrot": (x0, 8, x0 + 6, 14), "plate_blue": (2, 20, 10, 28)},
                wrist_image=wrist,
                wrist_object_boxes=None if wrist is None else {
                    "carrot": (w0, image_size // 2 - 6, w0 + 12, image_size // 2 + 6)},
            )
        )
    script = {
        "scene": "table",
        "objects": [{"name": "carrot", "colour": "orange", "category": "carrot"}],
        "goal": "carrot on plate_blue",
        "subgoals": ["pick carrot", "place on plate_blue"],
        "facts": {"which plate": "the blue one"},
    }
    return EpisodeRecord(
        task=task,
        variant=variant,
        seed=seed,
        instruction=instruction or "put the carrot on the plate",
        script=script,
        steps=steps,
        success=success,
        subgoal_fraction=1.0 if success else 0.5,
        fps=10,
        robot="panda",
    )
