"""Collab-Sim: the closed-loop ManiSkill3 benchmark with hidden scripts and scripted experts (paper Sec. 4).

``collabvla.sim.make(task, variant=..., seed=..., image_size=...)`` returns a gymnasium env; ``TASKS`` and
``VARIANTS`` list the names. Importing this package is light (no torch, ManiSkill or SAPIEN): they are
imported inside :func:`make`. See docs/sim.md.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from collabvla.sim.names import FETCH_TASKS, TASKS, VARIANT_WEIGHTS, VARIANTS, WIDOWX_TASKS
from collabvla.sim.variants import MIX, VARIANT_CHOICES

if TYPE_CHECKING:  # pragma: no cover
    import gymnasium as gym

__all__ = ["make", "TASKS", "VARIANTS", "VARIANT_CHOICES", "VARIANT_WEIGHTS", "FETCH_TASKS", "WIDOWX_TASKS",
           "MIX", "MissingAssetError"]

MIN_IMAGE_SIZE, MAX_IMAGE_SIZE = 32, 512


class MissingAssetError(RuntimeError):
    """An environment asked ManiSkill for an asset that is not on this machine (it would prompt to download)."""


def make(task: str, variant: str = "basic", seed: int | None = None, image_size: int = 64,
         render_mode: str | None = None, wrist_camera: bool = False) -> gym.Env:
    """A Collab-Sim environment for ``task`` (see ``TASKS``) and ``variant`` (``VARIANTS`` or ``"mix"``).

    ``seed`` is the first episode's seed (then seed + 1, ...); ``image_size`` the policy camera's side in
    pixels; ``render_mode="rgb_array"`` enables ``env.render()`` from a third-person camera (for videos);
    ``wrist_camera=True`` adds a camera on the gripper, whose frames (the same size) come as ``"wrist_image"``.
    The env's observation is ``{"image", "proprio", "instruction"}``; its hidden script is
    ``env.unwrapped.hidden_script``.
    """
    from collabvla.sim.tasks import check_task, family_module
    from collabvla.sim.variants import check_variant

    check_task(task)
    check_variant(variant)
    if not isinstance(image_size, int) or not MIN_IMAGE_SIZE <= image_size <= MAX_IMAGE_SIZE:
        raise ValueError(f"image_size must be an int in [{MIN_IMAGE_SIZE}, {MAX_IMAGE_SIZE}], got {image_size!r}")
    if seed is not None and not isinstance(seed, int):
        raise ValueError(f"seed must be an int or None, got {seed!r}")
    from collabvla.sim.vulkan import configure_vulkan

    configure_vulkan()
    guard_asset_downloads()
    from collabvla.sim.env import CollabSimWrapper

    env_cls = family_module(task).ENV
    return CollabSimWrapper(env_cls(variant=variant, image_size=image_size, first_seed=seed,
                                    render_mode=render_mode, wrist_camera=bool(wrist_camera)))


def guard_asset_downloads() -> None:
    """Make ManiSkill's asset-download prompt fail at once with an error naming the asset (offline safety)."""
    from mani_skill.utils import download_asset

    def refuse(message: str) -> bool:
        raise MissingAssetError(f"a Collab-Sim env needs an asset that is not on this machine and may not be "
                                f"downloaded: {message.strip()}")

    download_asset.prompt_yes_no = refuse
