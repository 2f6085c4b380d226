"""Which samples each training step reads: one rank's batches of a (seed, epoch) permutation, step after step.

    sampler = StepBatches(len(samples), rank, world_size, per_rank, seed, start_step)
    loader = DataLoader(EpochIndexed(samples), batch_sampler=sampler, collate_fn=samples.collate)

Epoch e is DistributedSampler's (seed, e) permutation, so a run resumed at step s reads what the uninterrupted run
reads from step s on; EpochIndexed lets a sample's flip follow its epoch inside DataLoader worker processes.
"""

from __future__ import annotations

from collections.abc import Iterator

from torch.utils.data import Dataset, DistributedSampler

from sqs.data.dataset import ShardDataset


class StepBatches:
    """One rank's batches, step after step, as lists of (epoch, sample index); usable as a DataLoader's
    batch_sampler. Epoch e is DistributedSampler's (seed, e) permutation, padded to a multiple of the world
    size, and this rank's slice of it; batches run on across epoch ends. Starts at step `start_step`."""

    def __init__(self, num_samples: int, rank: int, world_size: int, per_rank: int, seed: int, start_step: int = 0):
        self.sampler = DistributedSampler(range(num_samples), num_replicas=world_size, rank=rank, shuffle=True,
                                          seed=seed, drop_last=False)  # fmt: skip
        self.per_rank, self.start = per_rank, start_step * per_rank

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        per_epoch = len(self.sampler)
        position, epoch, order = self.start, -1, []
        while True:
            batch = []
            for _ in range(self.per_rank):
                e, offset = divmod(position, per_epoch)
                if e != epoch:
                    self.sampler.set_epoch(e)
                    epoch, order = e, list(self.sampler)
                batch.append((e, order[offset]))
                position += 1
            yield batch


class EpochIndexed(Dataset):
    """A ShardDataset addressed by (epoch, index), so that a sample's flip follows its epoch even inside
    DataLoader worker processes."""

    def __init__(self, dataset: ShardDataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]) -> dict:
        epoch, index = key
        self.dataset.set_epoch(epoch)
        return self.dataset[index]
