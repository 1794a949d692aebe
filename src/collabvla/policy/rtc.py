"""One action at a time, with the next chunk computed while the current one executes (``PolicyConfig.async_chunks``).

``ActionQueue`` is what ``CollabPolicy.select_action`` runs: the caller hands over one observation per control
step and gets one action back, so the policy itself counts how many actions of each chunk ran (the execution clock
has one owner). Three modes:

* ``"off"`` (synchronous): when ``execute_steps`` actions of the chunk have run, the next call computes a new
  chunk from its observation and the robot waits for it;
* ``"naive"`` (asynchronous): when the current chunk reaches its action ``execute_steps`` (its observation was
  ``execute_steps`` control steps ago, so chunks start ``execute_steps`` apart, the ``[PAST]`` gap of training), a
  background thread computes the next chunk from the current observation while the current chunk goes on; when it
  is ready, d steps later (the delay, measured), execution jumps to the new chunk's action d — its actions 0..d-1
  were planned for steps that have already run. Each chunk therefore runs its actions d .. d + execute_steps - 1,
  and needs ``chunk_size >= execute_steps + d``;
* ``"rtc"`` (real-time chunking, Black et al. 2025, "Real-Time Execution of Action Chunking Flow Policies"): as
  ``"naive"``, but the new chunk is sampled consistent with what will run meanwhile. The actions of the current
  chunk that have not run yet are the inpainting target (``rtc_weights``): the first d (d estimated), which will
  run during inference, with weight 1 (they are reproduced exactly), the rest of the overlap with weights decaying
  to 0, so the new chunk bends away from the old plan smoothly instead of jumping. With d = 0 nothing runs while a
  chunk is computed, so nothing is inpainted: RTC is then synchronous execution, and so is naive async.

RTC guides a flow-matching sampler with a ΠGDM correction (a vector-Jacobian product through the network at every
integration step). Our DiT predicts the clean chunk x0 (``prediction_type="sample"``) and samples by DDIM, so the
prefix enters by replacement in x0-space instead (``ActionExpert.sample``: x0 <- w x0_prefix + (1 - w) x0 before
each DDIM update): no backward pass, so inpainting costs nothing over plain sampling, and weight-1 rows come out
exactly. The inference delay is measured in control steps (calls between the start of an inference and the call
that finds it done), never assumed: the estimate is the largest of the last ``DELAY_WINDOW`` measurements.
``PolicyConfig.simulated_delay`` makes a chunk take exactly that many steps (simulation: the result is held back
until then), so runs are reproducible. A chunk that runs out before the next is ready makes the caller wait for it
(a stall, counted in ``stalls``; with a simulated delay the wait ends the delay early, as simulated time stands
still meanwhile); ``chunk_size >= execute_steps + delay`` avoids stalls.

Threads: at most one inference runs in the background; ``reset`` and ``close`` wait for it, so no thread outlives
an episode or a server session.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections import deque
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from collabvla.policy.policy import CollabPolicy
    from collabvla.policy.types import Observation, StepResult

ASYNC_MODES = ("off", "naive", "rtc")
DELAY_WINDOW = 3  # the delay estimate: the largest of the last this many measured delays


def rtc_weights(frozen: int, overlap: int) -> np.ndarray:
    """RTC's soft mask (Black et al. 2025, eq. 5) over ``overlap`` rows of the old chunk that have not run: 1 for
    the first ``frozen`` (they will run while the new chunk is computed), then c (e^c - 1) / (e - 1) with
    c = (overlap - i) / (overlap - frozen + 1), decaying towards 0 at the end of the overlap."""
    if not 0 <= frozen <= overlap:
        raise ValueError(f"rtc_weights: need 0 <= frozen ({frozen}) <= overlap ({overlap})")
    i = np.arange(overlap, dtype=np.float64)
    c = (overlap - i) / (overlap - frozen + 1)
    w = c * np.expm1(c) / math.expm1(1.0)
    w[:frozen] = 1.0
    return w.astype(np.float32)


class _Inference:
    """One chunk being computed in a background thread, started at control step ``start``."""

    def __init__(self, policy: CollabPolicy, obs: Observation, committed: np.ndarray | None, frozen: int,
                 start: int) -> None:
        self.start = start
        self.result: StepResult | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, args=(policy, obs, committed, frozen),
                                       name="collabvla-next-chunk", daemon=True)
        self.thread.start()

    def _run(self, policy: CollabPolicy, obs: Observation, committed: np.ndarray | None, frozen: int) -> None:
        try:
            self.result = policy.step(obs, committed=committed, frozen=frozen)
        except BaseException as exc:  # re-raised in the caller's thread by ActionQueue._adopt
            self.error = exc

    def done(self) -> bool:
        return not self.thread.is_alive()

    def wait(self) -> None:
        self.thread.join()


class ActionQueue:
    """Hands out one action per control step from the policy's chunks (see the module docstring)."""

    def __init__(self, policy: CollabPolicy) -> None:
        self.policy = policy
        self.mode = policy.config.async_chunks
        if self.mode not in ASYNC_MODES:
            raise ValueError(f"async_chunks: expected one of {ASYNC_MODES}, got {self.mode!r}")
        self.simulated_delay = policy.config.simulated_delay
        self._reset_state()

    def _reset_state(self) -> None:
        self.chunk: np.ndarray | None = None
        self.index = 0  # the next action of ``chunk`` to hand out
        self.clock = 0  # control steps handed out this episode
        self.last_start = 0  # the control step the current chunk's observation was taken at
        self.pending: _Inference | None = None
        self.delays: deque[int] = deque(maxlen=DELAY_WINDOW)
        self.last_result: StepResult | None = None
        self.stalls = 0  # control steps that waited for a chunk (async modes)

    # ------------------------------------------------------------------ lifecycle
    def reset(self) -> None:
        """Forget the episode; waits for a running inference first (no thread outlives it)."""
        self.close()
        self._reset_state()

    def close(self) -> None:
        if self.pending is not None:
            self.pending.wait()
            self.pending = None

    # ------------------------------------------------------------------ one control step
    @property
    def delay_estimate(self) -> int:
        """The inference delay in control steps: the largest recent measurement (0 before any)."""
        return max(self.delays, default=0)

    def next(self, obs: Observation) -> np.ndarray:
        """The action to execute now for ``obs`` (robot units, (action_dim,))."""
        s = self.policy.execute_steps
        if self.chunk is None:  # the episode's first chunk: nothing runs yet, so it is computed in place
            self._compute_now(obs)
        elif self.mode == "off":
            if self.index >= s:
                self._compute_now(obs)
        else:
            if self.pending is None and self.index >= s:
                self._start(obs)
            if self.pending is not None and self._ready():
                self._adopt()
                if self.index >= s:  # a delay of execute_steps or more: the new chunk is due for its successor now
                    self._start(obs)
            if self.index >= len(self.chunk):  # the chunk ran out before the next one came: wait for it
                if self.pending is None:
                    self._start(obs)
                self.stalls += 1
                self.pending.wait()  # a simulated delay not over yet ends here: the robot does not idle in between
                self._adopt()
        action = self.chunk[self.index].copy()
        self.index += 1
        self.clock += 1
        return action

    def _observation(self, obs: Observation) -> Observation:
        """``obs`` with the actions run since the last chunk's observation (the policy's clock and ``[PAST]``)."""
        executed = self.clock - self.last_start if self.chunk is not None else None
        self.last_start = self.clock
        return dataclasses.replace(obs, executed_actions=executed)

    def _compute_now(self, obs: Observation) -> None:
        self.last_result = self.policy.step(self._observation(obs))
        self.chunk, self.index = self.last_result.actions, 0

    def _start(self, obs: Observation) -> None:
        frozen = 0
        committed = None
        if self.mode == "rtc" and self.delay_estimate > 0:  # with no delay nothing runs meanwhile: plain sampling
            committed = self.chunk[self.index :]
            frozen = min(self.delay_estimate, len(committed))
            committed = committed if len(committed) else None
        self.pending = _Inference(self.policy, self._observation(obs), committed, frozen, self.clock)

    def _ready(self) -> bool:
        """Real time: whether the thread is done. Simulated: whether the delay is over (then waits for the thread,
        so that a run does not depend on how fast this machine is)."""
        p = self.pending
        if p is None:
            return False
        if self.simulated_delay is None:
            return p.done()
        if self.clock - p.start < self.simulated_delay:
            return False
        p.wait()
        return True

    def _adopt(self) -> None:
        p = self.pending
        self.pending = None
        if p.error is not None:
            raise p.error
        elapsed = self.clock - p.start
        self.delays.append(elapsed)
        self.last_result = p.result
        self.chunk = p.result.actions
        self.index = min(elapsed, len(self.chunk) - 1)  # its first ``elapsed`` actions were for steps already run
