"""Point Vulkan at the project's CPU driver (Mesa lavapipe) before SAPIEN is imported.

SAPIEN 3.0.3 renders through Vulkan and rejects Debian bookworm's Mesa 22.3 lavapipe; ``scripts/setup_vulkan.sh``
(run by ``make setup``) unpacks Mesa 25's lavapipe into ``third_party/mesa`` and writes
``third_party/mesa/lvp_icd.json``. :func:`configure_vulkan` sets ``VK_ICD_FILENAMES`` to that file unless

* the user already set ``VK_ICD_FILENAMES`` (their choice wins), or
* a GPU Vulkan driver is installed (an NVIDIA ICD in the standard ICD folders), which SAPIEN then uses.

``COLLABVLA_MESA_DIR`` overrides where the lavapipe folder is looked for (default: ``<repo>/third_party/mesa``).
Pure Python: imports nothing heavy, safe to call many times.
"""

from __future__ import annotations

import os
from pathlib import Path

_ICD_DIRS = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d")


def mesa_dir() -> Path:
    """The folder ``scripts/setup_vulkan.sh`` unpacks lavapipe into."""
    env = os.environ.get("COLLABVLA_MESA_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "third_party" / "mesa"


def gpu_icd_present() -> bool:
    """True when a GPU Vulkan ICD (NVIDIA's) is installed system-wide."""
    return any(Path(d).is_dir() and any(Path(d).glob("nvidia*.json")) for d in _ICD_DIRS)


def configure_vulkan() -> str:
    """Set ``VK_ICD_FILENAMES`` for SAPIEN if needed; return a one-line description of the choice.

    Must run before ``sapien`` is first imported (``collabvla.sim.make`` calls it). Never raises: when no
    driver is found, SAPIEN's own error follows, and :func:`vulkan_help` explains how to fix it.
    """
    if os.environ.get("VK_ICD_FILENAMES"):
        return f"user-set VK_ICD_FILENAMES={os.environ['VK_ICD_FILENAMES']}"
    if gpu_icd_present():
        return "system GPU Vulkan driver"
    icd = mesa_dir() / "lvp_icd.json"
    if icd.is_file():
        os.environ["VK_ICD_FILENAMES"] = str(icd)
        return f"project lavapipe {icd}"
    return "no Vulkan driver found"


def default_render_backend() -> str:
    """ManiSkill's ``render_backend`` for Collab-Sim envs: ``"gpu"`` when the Vulkan driver in use is NVIDIA's
    (``VK_ICD_FILENAMES`` names it, or it is unset and NVIDIA's ICD is installed), else ``"cpu"`` (lavapipe)."""
    icd = os.environ.get("VK_ICD_FILENAMES")
    if icd:
        return "gpu" if "nvidia" in icd.lower() else "cpu"
    return "gpu" if gpu_icd_present() else "cpu"


def vulkan_help() -> str:
    """What to do when SAPIEN cannot create a Vulkan device."""
    return (
        "SAPIEN found no usable Vulkan device. Run `bash scripts/setup_vulkan.sh` (part of `make setup`) to "
        f"unpack Mesa 25 lavapipe into {mesa_dir()}, or set VK_ICD_FILENAMES to a working ICD json."
    )
