"""The training batches of each optimizer step, drawn reproducibly from the step's own seed, in this process
or ahead of the loop in DataLoader workers."""

from __future__ import annotations

from typing import Iterator

import numpy as np
import torch

from icadapt.data.windows import WindowDataset


class StepBatches(torch.utils.data.Dataset):
    """Item ``step``: the noise seed and the batch of that optimizer step, drawn as the training loop draws
    them, from one generator seeded by ``(seed, process, step)``; whoever draws it, in whatever order,
    gets the same. A map-style dataset, so that a `torch.utils.data.DataLoader` over the steps to go
    returns them in order whatever its number of workers."""

    def __init__(self, dataset: WindowDataset, seed: int, process: int, batch_size: int) -> None:
        self.dataset, self.seed, self.process, self.batch_size = dataset, seed, process, batch_size

    def __getitem__(self, step: int) -> tuple[int, dict[str, torch.Tensor]]:
        rng = np.random.default_rng([self.seed, self.process, int(step)])
        noise_seed = int(rng.integers(2**62))  # first, then the windows: the order the loop always drew them in
        return noise_seed, self.dataset.sample_batch(rng, self.batch_size)


def step_batches(source: StepBatches, steps: range, num_workers: int = 0,
                 pin_memory: bool = False) -> Iterator[tuple[int, dict[str, torch.Tensor]]]:
    """``source``'s items for ``steps``, in order: drawn here, one per step, with ``num_workers=0``; else by
    a DataLoader whose workers draw ahead (two batches each) into ``pin_memory`` pages. The workers stop
    when the iteration ends or the generator is closed."""
    if num_workers == 0:
        for step in steps:
            yield source[step]
        return
    # Its own generator: a DataLoader seeds its workers from torch's global one otherwise, whose draws (dropout)
    # would then differ from an in-loop run's. The workers draw nothing from theirs.
    loader = torch.utils.data.DataLoader(source, batch_size=None, sampler=steps, num_workers=num_workers,
                                         pin_memory=pin_memory, prefetch_factor=2,
                                         generator=torch.Generator().manual_seed(source.seed))
    iterator = iter(loader)
    try:
        for noise_seed, batch in iterator:
            yield int(noise_seed), batch
    finally:
        del iterator  # shuts the workers down now, not whenever the garbage collector gets to it
