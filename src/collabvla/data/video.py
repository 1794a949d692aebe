"""Episode frames as MP4 through PyAV, the way LeRobot v3 stores camera streams.

Encoding: H.264 through ``libx264rgb`` at ``crf=0`` with pixel format ``rgb24`` (High 4:4:4 Predictive) -
lossless in RGB, so decoded frames equal the recorded ones bit for bit, and ~10x smaller than raw frames on
simulator images. (``yuv420p`` halves the chroma resolution: on 64x64 frames a 4 cm object is ~8 px and its
colour bleeds by up to ~90 grey levels; LeRobot's default AV1 ``yuv420p`` is worse still.) Each frame's
presentation time is ``frame_index / fps`` exactly (time base ``1/fps``), which LeRobot checks to 1e-4 s.

Decoding reads the frames of one episode out of a file that may hold many (LeRobot locates an episode by
``from_timestamp``/``to_timestamp``), checks that each frame's time matches its index, and raises
``DatasetError`` - never returns zeros - on a missing, truncated or corrupt file.
"""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from collabvla.data.errors import DatasetError

CODEC = "libx264rgb"
PIX_FMT = "rgb24"
CODEC_OPTIONS = {"crf": "0", "preset": "veryfast", "g": "30"}


def encode_video(path: Path, frames: np.ndarray, fps: int) -> dict[str, object]:
    """Write ``frames`` (T, H, W, 3) uint8 to ``path`` as MP4; returns LeRobot's ``video.*`` info dict."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or frames.shape[0] == 0:
        raise ValueError(f"frames: expected a non-empty (T, H, W, 3) uint8 array, got {frames.shape} {frames.dtype}")
    _, height, width, _ = frames.shape
    with av.open(str(path), mode="w", format="mp4") as container:
        stream = container.add_stream(CODEC, rate=fps)
        stream.width, stream.height, stream.pix_fmt = width, height, PIX_FMT
        stream.time_base = Fraction(1, fps)
        stream.options = dict(CODEC_OPTIONS)
        for i, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts = i
            frame.time_base = Fraction(1, fps)
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return {
        "video.height": height,
        "video.width": width,
        "video.codec": "h264",
        "video.pix_fmt": PIX_FMT,
        "video.is_depth_map": False,
        "video.fps": fps,
        "video.channels": 3,
        "has_audio": False,
    }


def decode_video(
    path: Path, field: str, from_timestamp: float, length: int, fps: int, tolerance_s: float = 1e-4
) -> np.ndarray:
    """The ``length`` frames of one episode starting at ``from_timestamp`` in ``path``, as (T, H, W, 3) uint8.

    ``field`` (the camera's feature key) only names the stream in errors.
    """
    if not os.path.isfile(path):
        raise DatasetError(path, field, "video file is missing")
    frames: list[np.ndarray] = []
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise DatasetError(path, field, "file holds no video stream")
            stream = container.streams.video[0]
            if from_timestamp > 0:
                # seek to the keyframe at or before the episode's first frame, then decode forward
                container.seek(int(from_timestamp / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                t = frame.time
                if t is None:
                    raise DatasetError(path, field, "a decoded frame carries no timestamp")
                if t < from_timestamp - tolerance_s:
                    continue
                expected = from_timestamp + len(frames) / fps
                if abs(t - expected) > tolerance_s:
                    if t > expected:
                        break  # the episode ended early (checked below) or the next one begins
                    raise DatasetError(path, field, f"frame at {t:.6f} s, expected {expected:.6f} s")
                frames.append(frame.to_ndarray(format="rgb24"))
                if len(frames) == length:
                    break
    except av.error.FFmpegError as exc:
        raise DatasetError(path, field, f"cannot decode video: {exc}") from exc
    if len(frames) != length:
        raise DatasetError(
            path,
            field,
            f"expected {length} frames (meta/episodes length) from {from_timestamp:.4f} s, decoded {len(frames)}",
        )
    return np.stack(frames)
