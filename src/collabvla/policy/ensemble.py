"""Action smoothing: the similarity-weighted ensemble of paper eq. 9 (after CogACT).

For the action at time t, the current prediction a_t(o_t) and the cached predictions of the same timestep
made at earlier steps, a_t(o_{t-k}) for k = 1..K, are averaged with weights

    w_k = exp(alpha * cos(a_t(o_t), a_t(o_{t-k}))) / sum_j exp(alpha * cos(a_t(o_t), a_t(o_{t-j}))),

alpha = 0.1. Every row of a returned chunk is smoothed this way (rows are timesteps t, t+1, ...). The buffer
holds raw predictions (never smoothed ones) and is cleared on ``reset()``.
"""

from __future__ import annotations

from collections import deque

import numpy as np


def ensemble_weights(current: np.ndarray, candidates: np.ndarray, alpha: float) -> np.ndarray:
    """Normalised weights of eq. 9 for ``candidates`` (n, d) against ``current`` (d,)."""
    norms = np.linalg.norm(candidates, axis=1) * np.linalg.norm(current)
    cos = np.where(norms > 0, candidates @ current / np.where(norms > 0, norms, 1.0), 0.0)
    logits = alpha * cos
    w = np.exp(logits - logits.max())
    return w / w.sum()


class ActionEnsemble:
    """Keeps the last ``window`` raw chunks with their start times and blends overlapping timesteps."""

    def __init__(self, window: int = 4, alpha: float = 0.1):
        if window < 0:
            raise ValueError(f"ensemble window must be >= 0, got {window}")
        self.window, self.alpha = window, alpha
        self._chunks: deque[tuple[int, np.ndarray]] = deque(maxlen=max(window, 1))

    def reset(self) -> None:
        self._chunks.clear()

    def __call__(self, chunk: np.ndarray, t: int) -> np.ndarray:
        """Smooth ``chunk`` (k, d) predicted at time ``t``; then remember it."""
        chunk = np.asarray(chunk, dtype=np.float32)
        out = chunk.copy()
        if self.window > 0:
            for j in range(chunk.shape[0]):
                cands = [chunk[j]] + [c[t + j - s] for s, c in self._chunks if 0 <= t + j - s < c.shape[0]]
                if len(cands) > 1:
                    stack = np.stack(cands)
                    out[j] = ensemble_weights(chunk[j], stack, self.alpha) @ stack
            self._chunks.append((t, chunk))
        return out
