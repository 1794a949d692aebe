"""LeRobot v3.0 dataset I/O: write Collab-Sim episodes, read ours or a user's.

The pieces, one module each:

* ``lerobot_writer.LeRobotWriter`` - appends ``EpisodeRecord``s, every episode committed atomically;
* ``lerobot_reader.LeRobotEpisodes`` - opens and validates a dataset, yields decoded ``Episode``s and
  their frames, and its ``norm_stats`` (``NormStats`` per action/proprio feature, stored under meta/);
* ``lerobot_layout`` - paths and feature schema; ``video`` - lossless MP4 through PyAV;
  ``lerobot_stats`` - stats.json; ``errors.DatasetError`` - what a bad dataset raises.

See docs/data.md for the layout, the choices made, and the check against the real ``lerobot`` library.
"""

from __future__ import annotations

from collabvla.data.errors import DatasetError
from collabvla.data.lerobot_reader import Episode, LeRobotEpisodes
from collabvla.data.lerobot_writer import LeRobotWriter, WriterConfig
from collabvla.data.norm_stats import NormStats

__all__ = ["DatasetError", "Episode", "LeRobotEpisodes", "LeRobotWriter", "NormStats", "WriterConfig"]
