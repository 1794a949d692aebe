"""The quickstart's thread choice: as many torch threads as CPUs are idle, never fewer than one."""

from __future__ import annotations

import os

from collabvla.quickstart import choose_threads, idle_cpus


def test_threads_follow_the_idle_cpus():
    assert choose_threads(0.0) == 1  # a busy machine: one thread (two collapse throughput)
    assert choose_threads(0.6) == 1
    assert choose_threads(1.8) == 2  # two idle cores: two threads
    assert choose_threads(7.9) == 8


def test_idle_cpus_is_measured_within_the_machine():
    idle = idle_cpus(interval=0.2)
    assert 0.0 <= idle <= (os.cpu_count() or 1) + 1e-6
