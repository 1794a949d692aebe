"""The order in which a run visits its samples: seeded, resumable, and the same for any number of processes.

Epoch ``e`` is a permutation of the dataset drawn from ``(seed, e)``. It is cut into *global* batches of
``batch_size * world_size`` samples (a last partial batch is dropped); process ``r`` takes the ``r``-th slice of
``batch_size`` samples of each global batch. So 2 processes with batch B see exactly the samples 1 process with
batch 2B sees, split in halves (what makes DDP equal the doubled batch), and micro-batch ``m`` is a pure
function of ``m``: a resumed run starts at its saved position without replaying the data.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch

from collabvla.errors import ConfigError


class DataOrder:
    """An endless batch sampler (``DataLoader(batch_sampler=...)``) from micro-batch ``start`` onwards."""

    def __init__(
        self,
        num_samples: int,
        batch_size: int,
        *,
        world_size: int = 1,
        rank: int = 0,
        seed: int = 0,
        shuffle: bool = True,
        start: int = 0,
    ):
        if batch_size <= 0:
            raise ConfigError(f"batch_size: expected a positive int, got {batch_size}")
        if not 0 <= rank < world_size:
            raise ConfigError(f"rank: expected 0 <= rank < world_size={world_size}, got {rank}")
        self.global_batch = batch_size * world_size
        if num_samples < self.global_batch:
            raise ConfigError(
                f"dataset: {num_samples} samples is fewer than one global batch of {self.global_batch} "
                f"(batch size {batch_size} x {world_size} process(es)); lower --batch-size or add data"
            )
        self.num_samples = num_samples
        self.batch_size = batch_size
        self.world_size = world_size
        self.rank = rank
        self.seed = seed
        self.shuffle = shuffle
        self.start = start
        self.batches_per_epoch = num_samples // self.global_batch

    def epoch_of(self, micro_batch: int) -> int:
        return micro_batch // self.batches_per_epoch

    def _permutation(self, epoch: int) -> torch.Tensor:
        if not self.shuffle:
            return torch.arange(self.num_samples)
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        return torch.randperm(self.num_samples, generator=generator)

    def batch(self, micro_batch: int, permutation: torch.Tensor | None = None) -> list[int]:
        """This process's sample indices of micro-batch ``micro_batch``."""
        epoch, j = divmod(micro_batch, self.batches_per_epoch)
        perm = self._permutation(epoch) if permutation is None else permutation
        lo = j * self.global_batch + self.rank * self.batch_size
        return perm[lo : lo + self.batch_size].tolist()

    def positions(self, micro_batch: int) -> tuple[int, list[int]]:
        """(epoch, positions in that epoch's permutation) of this process's micro-batch ``micro_batch``.

        A position names a sample slot independently of the number of processes, so per-sample randomness
        keyed by it (the diffusion noise) is the same for 2 processes with batch B and 1 with batch 2B.
        """
        epoch, j = divmod(micro_batch, self.batches_per_epoch)
        lo = j * self.global_batch + self.rank * self.batch_size
        return epoch, list(range(lo, lo + self.batch_size))

    def __iter__(self) -> Iterator[list[int]]:
        m = self.start
        epoch, perm = -1, None
        while True:
            if self.epoch_of(m) != epoch:
                epoch = self.epoch_of(m)
                perm = self._permutation(epoch)
            yield self.batch(m, perm)
            m += 1


__all__ = ["DataOrder"]
