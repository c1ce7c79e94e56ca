"""Streaming, shuffled batches from a dataset on disk, one HDF5 handle set per worker.

Shuffling is two-level so that reads stay contiguous while batches mix every shard: the
training rows are grouped into blocks of `block_rows` consecutive rows of one file; each epoch
the blocks are permuted across all files, their rows concatenated and cut into windows of
`window_batches * batch_size` rows; a worker reads a window block by block (one slice per
block), permutes the rows of the window in memory and yields its batches. Memory per worker is
one window, whatever the dataset size. The order depends only on (seed, epoch), so a resumed
run sees the same batches; `skip_batches` starts an epoch mid-way without reading the skipped
windows.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from train.data import Dataset, soft_labels


class BlockShuffleStream(IterableDataset):
    """Batches (depth (B, S, S) float32 metres, z (B,) float32 metres, label (B,) int64) of `rows`;
    then the soft target (B,) float32 of train.data.soft_labels, with `soft`; then each row's
    image_id (B,) int64, with `group_rows`.

    rows : (n,) int global row numbers of `dataset` to draw from
    shuffle : permute blocks and rows each epoch (training) or keep file order (validation)
    drop_last : drop the final partial batch of an epoch (training)
    rank, world : this process's share under DDP; windows are dealt round-robin over
        world x workers streams, and every rank gets the same number of batches
    soft : also yield each row's soft target (its robust quality against the dataset's threshold)
    group_rows : > 0 (with shuffle): a window's rows are dealt in runs of up to this many rows of
        one rendered image (the runs in random order, the rows of an image shuffled before they
        are cut), so that a batch holds several candidates of each of its images for a loss
        between them (train.fit.pairwise_rank_loss); each row's image_id is yielded too
    """

    def __init__(self, dataset: Dataset, rows: np.ndarray, batch_size: int, *, shuffle: bool,
                 seed: int = 0, block_rows: int = 256, window_batches: int = 32,
                 drop_last: bool | None = None, rank: int = 0, world: int = 1, soft: bool = False,
                 group_rows: int = 0):
        self.dataset = dataset
        self.soft = soft
        self.group_rows = group_rows
        self.rows = np.sort(np.asarray(rows, dtype=np.int64))
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.drop_last = shuffle if drop_last is None else drop_last
        self.seed = seed
        self.rank, self.world = rank, world
        self.epoch, self.skip_batches = 0, 0
        file_of = np.searchsorted(dataset.offsets, self.rows, side="right") - 1
        local = self.rows - dataset.offsets[file_of]
        # npz files decompress whole: a Dex-Net file is one block
        per_block = max(dataset.file_rows(i) for i in range(len(dataset.files))) \
            if dataset.format == "dexnet" else block_rows
        key = file_of * (int(dataset.offsets[-1]) + 1) + local // per_block
        self._block_starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        self._block_ends = np.r_[self._block_starts[1:], len(self.rows)]
        self._file_of, self._local = file_of, local
        window_rows = window_batches * batch_size
        if world > 1:
            # all ranks must take the same number of steps: shrink windows to fit, drop the tail
            per_rank = len(self.rows) // world // batch_size * batch_size
            window_rows = max(batch_size, min(window_rows, per_rank))
        self.window_rows = window_rows

    def set_epoch(self, epoch: int, skip_batches: int = 0) -> None:
        """Draw epoch `epoch`'s order and start after its first `skip_batches` batches (this rank)."""
        self.epoch, self.skip_batches = epoch, skip_batches

    def _order(self) -> np.ndarray:
        """Positions into self.rows in this epoch's order (blocks permuted, rows kept)."""
        n_blocks = len(self._block_starts)
        if not self.shuffle:
            return np.arange(len(self.rows))
        perm = np.random.default_rng([self.seed, self.epoch]).permutation(n_blocks)
        lengths = (self._block_ends - self._block_starts)[perm]
        # vectorised concatenation of the permuted blocks' position ranges
        starts = np.repeat(self._block_starts[perm] - np.r_[0, np.cumsum(lengths)[:-1]], lengths)
        return starts + np.arange(lengths.sum())

    def _windows(self) -> list[np.ndarray]:
        order = self._order()
        n = len(order)
        if self.world > 1:
            n = n // (self.window_rows * self.world) * (self.window_rows * self.world)
            if n == 0:
                n = len(order) // (self.batch_size * self.world) * (self.batch_size * self.world)
        windows = [order[i:i + self.window_rows] for i in range(0, n, self.window_rows)]
        return windows[self.rank::self.world]

    def _window_batches(self, size: int) -> int:
        return size // self.batch_size if self.drop_last else -(-size // self.batch_size)

    def __len__(self) -> int:
        return sum(self._window_batches(len(w)) for w in self._windows())

    def __iter__(self):
        info = get_worker_info()
        worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
        windows = self._windows()
        counts = np.array([sum(self._window_batches(len(w)) for w in windows[k::workers])
                           for k in range(workers)])
        taken, order = _round_robin_resume(counts, self.skip_batches)
        if worker >= len(order):
            return
        # the DataLoader restarts its cycle at worker 0: this worker plays the stream that is due
        stream = int(order[worker])
        skip = int(taken[stream])
        for index in range(stream, len(windows), workers):
            positions = windows[index]
            n_batches = self._window_batches(len(positions))
            if skip >= n_batches:
                skip -= n_batches
                continue
            arrays = self._read(positions)
            if self.shuffle:
                rng = np.random.default_rng([self.seed, self.epoch, index])
                if self.group_rows:  # the last member is the image id
                    perm = grouped_permutation(arrays[-1], self.group_rows, rng)
                else:
                    perm = rng.permutation(len(positions))
                arrays = tuple(a[perm] for a in arrays)
            for b in range(skip, n_batches):
                part = slice(b * self.batch_size, (b + 1) * self.batch_size)
                depth, z, label, *extra = (a[part] for a in arrays)
                yield (torch.from_numpy(depth), torch.from_numpy(z),
                       torch.from_numpy(label.astype(np.int64)), *map(torch.from_numpy, extra))
            skip = 0

    def _read(self, positions: np.ndarray):
        """(depth, z, label[, soft target][, image_id]) of the rows at `positions` (into
        self.rows), in sorted order, read one contiguous slice per block."""
        fields = ("depth_ims", "grasp_depth", "label", *(("robust_quality",) if self.soft else ()))
        positions = np.sort(positions)
        file_of, local = self._file_of[positions], self._local[positions]
        block = np.searchsorted(self._block_starts, positions, side="right") - 1
        cuts = np.flatnonzero(np.r_[True, block[1:] != block[:-1], True])
        parts = []
        for a, b in zip(cuts[:-1], cuts[1:]):
            lo, hi = int(local[a]), int(local[b - 1]) + 1
            chunk = self.dataset.read(int(file_of[a]), lo, hi, fields)
            take = local[a:b] - lo
            parts.append(tuple(chunk[name][take] for name in fields))
        arrays = [np.concatenate([p[i] for p in parts]) for i in range(len(fields))]
        if self.soft:
            arrays[3] = soft_labels(arrays[3], self.dataset.label_threshold)
        if self.group_rows:
            arrays.append(self.dataset.ids["image_id"][self.rows[positions]])
        return tuple(arrays)


def grouped_permutation(images: np.ndarray, group_rows: int,
                        rng: np.random.Generator) -> np.ndarray:
    """A permutation of range(len(images)) made of runs of up to `group_rows` positions that
    share an image id: each image's positions in random order, cut into runs, the runs of all
    images in random order. images : (n,) int ids."""
    order = rng.permutation(len(images))
    order = order[np.argsort(images[order], kind="stable")]  # by image, shuffled within each
    sorted_images = images[order]
    first = np.flatnonzero(np.r_[True, sorted_images[1:] != sorted_images[:-1]])
    rank_in_image = np.arange(len(order)) - np.repeat(first, np.diff(np.r_[first, len(order)]))
    run_start = np.flatnonzero(np.r_[True, (sorted_images[1:] != sorted_images[:-1])
                                     | (rank_in_image[1:] % group_rows == 0)])
    runs = np.split(order, run_start[1:])
    return np.concatenate([runs[i] for i in rng.permutation(len(runs))])


def _round_robin_resume(counts: np.ndarray, skip: int) -> tuple[np.ndarray, np.ndarray]:
    """A DataLoader takes one batch from each of its worker streams in turn, passing over
    exhausted ones. Given each stream's batch count, return (taken, order): how many of each
    stream's batches are among the first `skip` yielded, and the streams that still have
    batches in the cyclic order in which they are due next."""
    taken = np.zeros_like(counts)
    remaining = counts.copy()
    due = 0  # the stream whose turn comes next
    while skip > 0 and remaining.sum() > 0:
        active = np.flatnonzero(remaining > 0)
        rounds = min(int(remaining[active].min()), skip // len(active))
        if rounds == 0:  # a partial round: the first `skip` active streams give one each
            first = active[:skip]
            taken[first] += 1
            remaining[first] -= 1
            due = int(first[-1]) + 1
            break
        taken[active] += rounds
        remaining[active] -= rounds
        skip -= rounds * len(active)
    active = np.flatnonzero(remaining > 0)
    order = active[np.argsort((active - due) % len(counts), kind="stable")]
    return taken, order


def make_loader(stream: BlockShuffleStream, workers: int, pin_memory: bool = False) -> DataLoader:
    """A DataLoader over `stream`'s ready-made batches; its own generator keeps the global torch
    RNG untouched, so creating it does not shift augmentation or resume draws."""
    return DataLoader(stream, batch_size=None, num_workers=workers, pin_memory=pin_memory,
                      generator=torch.Generator(), prefetch_factor=4 if workers else None,
                      persistent_workers=False)
