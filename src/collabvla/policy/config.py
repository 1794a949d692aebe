"""Runtime switches of ``CollabPolicy``: each latency feature of paper Sec. 3.3 can be turned off to measure it."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from collabvla.config import CollabVLAConfig


@dataclass(frozen=True)
class PolicyConfig:
    parallel_act: bool = True  # stop decoding at the first [ACT] id and fill the K queries in one forward
    use_kv_cache: bool = True  # reuse keys/values while decoding (off: re-run the whole sequence per token)
    cache_past_frame: bool = True  # the [PAST] features are the previous step's [NOW] (off: re-encode)
    reflect_every: int = 1  # decode a new reflection every N steps; in between reuse it
    refresh_act_states: bool = True  # between re-reflections re-run [ACT] on the new frame (off: reuse them)
    # each step's forwards use every projection's LoRA experts merged into one weight under that step's gate
    # (experts.RoutingContext.merged: the same eq. 2, one matmul instead of five; off: the experts' own matmuls)
    merge_experts: bool = True
    # with merge_experts and the KV cache, the decode steps after each prefill run on model/fused_decoder.py's
    # FusedDecoder (q/k/v and gate/up as one matmul each, a preallocated cache; the same numbers, fewer ops)
    fused_decode: bool = True
    # Actions the caller executes open-loop from each chunk (the ensemble's clock). None: the checkpoint's
    # config.execute_steps, the [PAST] gap its training samples had (resolve_execute_steps).
    execute_steps: int | None = None
    ensemble: bool = True  # similarity-weighted action ensemble (eq. 9)
    ensemble_window: int = 4  # K: cached predictions blended per timestep
    ensemble_alpha: float = 0.1
    diffusion_steps: int | None = None  # DDIM steps (None: the model config's)
    noise_scale: float = 1.0  # scale of the DDIM sampler's initial noise (0: deterministic chunks; docs/model.md)
    # Ask when p(ask) >= this. None: the checkpoint's calibrated threshold (`collabvla calibrate`), else the model
    # config's ask_threshold (collabvla.calibration.resolve_ask_threshold); a number here wins over both.
    ask_threshold: float | None = None
    # select_action's execution (policy/rtc.py): "off" computes each chunk when the last one's execute_steps ran;
    # "naive" computes the next one in a background thread while the current one runs; "rtc" also inpaints it to
    # agree with the actions that run meanwhile (real-time chunking). The ensemble is not applied in async modes.
    async_chunks: str = "off"
    # Simulation: each chunk becomes available exactly this many control steps after its observation (None: when
    # the background thread is done, in real time).
    simulated_delay: int | None = None

    def __post_init__(self) -> None:
        from collabvla.policy.rtc import ASYNC_MODES

        if self.async_chunks not in ASYNC_MODES:
            raise ValueError(f"async_chunks must be one of {ASYNC_MODES}, got {self.async_chunks!r}")
        if self.simulated_delay is not None and self.simulated_delay < 0:
            raise ValueError(f"simulated_delay must be >= 0 or None, got {self.simulated_delay}")
        if self.reflect_every < 1:
            raise ValueError(f"reflect_every must be >= 1, got {self.reflect_every}")
        if self.execute_steps is not None and self.execute_steps < 1:
            raise ValueError(f"execute_steps must be >= 1, got {self.execute_steps}")
        if self.noise_scale < 0:
            raise ValueError(f"noise_scale must be >= 0, got {self.noise_scale}")
        if self.ask_threshold is not None and not 0.0 <= self.ask_threshold <= 1.0:
            raise ValueError(f"ask_threshold must be in [0, 1] or None, got {self.ask_threshold}")
        if self.ensemble_window < 0:
            raise ValueError(f"ensemble_window must be >= 0, got {self.ensemble_window}")


def resolve_execute_steps(model_config: CollabVLAConfig, requested: int | None) -> int:
    """The actions executed per step: ``requested``, else the checkpoint's ``execute_steps``.

    ``execute_steps`` also sets how far back the ``[PAST]`` frame of the model's training samples was; running with
    another number shows the model a ``[PAST]`` gap it never saw, which this warns about (it stays allowed: e.g.
    to measure re-planning rates).
    """
    trained = model_config.execute_steps
    if requested is None:
        return trained
    if requested != trained:
        warnings.warn(
            f"execute_steps={requested}, but this checkpoint was trained with [PAST] {trained} env steps before "
            f"[NOW] (config.execute_steps={trained}): its [PAST] frame now means something else",
            stacklevel=2,
        )
    return requested
