"""Vulkan driver choice: lavapipe and CPU rendering unless a GPU driver is installed and not overridden."""

from __future__ import annotations

from collabvla.sim import vulkan


def test_render_backend_follows_the_driver(monkeypatch):
    monkeypatch.delenv("VK_ICD_FILENAMES", raising=False)
    monkeypatch.setattr(vulkan, "gpu_icd_present", lambda: True)
    assert vulkan.default_render_backend() == "gpu"
    assert vulkan.configure_vulkan() == "system GPU Vulkan driver"
    monkeypatch.setattr(vulkan, "gpu_icd_present", lambda: False)
    assert vulkan.default_render_backend() == "cpu"


def test_a_user_set_icd_wins(monkeypatch):
    monkeypatch.setattr(vulkan, "gpu_icd_present", lambda: True)
    monkeypatch.setenv("VK_ICD_FILENAMES", "/somewhere/lvp_icd.json")
    assert vulkan.default_render_backend() == "cpu"
    assert vulkan.configure_vulkan().startswith("user-set")
    monkeypatch.setenv("VK_ICD_FILENAMES", "/usr/share/vulkan/icd.d/nvidia_icd.json")
    assert vulkan.default_render_backend() == "gpu"
