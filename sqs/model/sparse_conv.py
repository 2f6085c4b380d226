"""Submanifold sparse 3D convolution in plain torch, over a voxel hash table.

Used for the decoder's "sparse 3D self-encoding": the Gaussians' means are voxelised (0.5 m voxels over the
point-cloud range, GaussianFormer's `spconv3d_module.py`) and a kernel-5 submanifold convolution mixes the
query features of neighbouring voxels. Submanifold means outputs exist only at occupied voxels, and only
occupied voxels contribute, so the result equals a dense `conv3d` over a grid holding the voxel features
(zeros elsewhere), read back at the occupied voxels.

How it runs, in time and memory linear in the number of Gaussians M (for a fixed kernel):
1. each row's voxel (b, x, y, z) becomes one int64 key, inserted into an open-addressing hash table
   (`VoxelHashTable`, vectorised linear probing, capacity >= 2 M);
2. for each of the k³ kernel offsets, every voxel looks up its neighbour's key (-1 when empty);
3. gather-GEMM-scatter: the neighbours' features are gathered once, each offset's rows are multiplied by that
   offset's weight, (P_t, Cin) @ (Cin, Cout), and the products are added into their centre voxels' outputs.

Several Gaussians in one voxel (GaussianFormer's spconv hands spconv duplicate indices): the voxel gets one
input feature and every Gaussian in it gets the voxel's output, so duplicates share an equal feature — the
authors' own description of their module (huang-yh/GaussianFormer#19). Which duplicate's feature spconv keeps is
left to its hash insertion order; here `pool="first"` keeps the lowest row index (deterministic), and
`pool="mean"` averages the duplicates' features instead (a departure, offered as an option).

The weight has spconv 2.x's layout (Cout, kx, ky, kz, Cin), so spconv checkpoints load as they are; tap
(i, j, l) multiplies the neighbour at offset (i - r, j - r, l - r) in (x, y, z), r = k // 2, i.e. the same
cross-correlation as `F.conv3d` with weight.permute(0, 4, 1, 2, 3) over a grid laid out (X, Y, Z).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

POOLS = ("first", "mean")
_EMPTY = -1
# An odd multiplier: k -> k * C mod 2^n is a bijection, so 2^n consecutive keys never collide; keys stay below
# 2^38 and C below 2^24, so the product fits int64 without overflow.
_HASH_MULTIPLIER = 0x9E3779


def _hash(keys: Tensor, mask: int) -> Tensor:
    h = keys * _HASH_MULTIPLIER
    return (h ^ (h >> 29)) & mask


class VoxelHashTable:
    """Open-addressing hash table from non-negative int64 keys to dense voxel ids 0..V-1.

    Built from the keys of M rows (duplicates allowed). Attributes after construction:
        voxel_of_row: (M,) int64, the voxel id of each row;
        first_row: (V,) int64, the lowest row index in each voxel;
        num_voxels: V.
    `lookup(queries)` maps (Q,) int64 keys to voxel ids, -1 where a key is absent.
    Insertion and lookup probe all pending keys at once, one probe distance per step; with the load factor kept
    at or below 1/2 the expected probe count is small, so both are linear in the number of keys.
    """

    def __init__(self, keys: Tensor):
        if keys.dim() != 1 or keys.dtype != torch.int64:
            raise ValueError(f"keys: expected a 1-D int64 tensor, got {tuple(keys.shape)} {keys.dtype}")
        num_rows = keys.shape[0]
        if num_rows and not 0 <= int(keys.min()) <= int(keys.max()) < 2**38:
            raise ValueError("keys: expected voxel keys in [0, 2^38) (batch x grid size too large?)")
        capacity = 1 << max(4, math.ceil(math.log2(max(2 * num_rows, 1))))
        self.mask = capacity - 1
        self.table = torch.full((capacity,), _EMPTY, dtype=torch.int64, device=keys.device)
        slot_of_row = torch.empty(num_rows, dtype=torch.int64, device=keys.device)
        pending = torch.arange(num_rows, device=keys.device)
        start = _hash(keys, self.mask)
        for probe in range(capacity):
            if pending.numel() == 0:
                break
            slot = (start[pending] + probe) & self.mask
            key = keys[pending]
            free = self.table[slot] == _EMPTY
            # Rival keys claiming one free slot: one write wins, the others see a foreign key and probe on.
            # Copies of one key move in lockstep (same hash, same probe), so they always land together.
            self.table[slot[free]] = key[free]
            placed = self.table[slot] == key
            slot_of_row[pending[placed]] = slot[placed]
            pending = pending[~placed]
        occupied = self.table != _EMPTY
        self.voxel_of_slot = torch.cumsum(occupied, 0) - 1  # dense id of each occupied slot
        self.num_voxels = int(occupied.sum())
        self.voxel_of_row = self.voxel_of_slot[slot_of_row]
        rows = torch.arange(num_rows, device=keys.device)
        self.first_row = torch.full((self.num_voxels,), num_rows, dtype=torch.int64, device=keys.device)
        self.first_row.scatter_reduce_(0, self.voxel_of_row, rows, reduce="amin")

    def lookup(self, queries: Tensor) -> Tensor:
        """(Q,) int64 keys -> (Q,) voxel ids, -1 for keys not in the table."""
        result = torch.full_like(queries, -1)
        pending = torch.arange(queries.shape[0], device=queries.device)
        start = _hash(queries, self.mask)
        for probe in range(self.mask + 1):
            if pending.numel() == 0:
                break
            slot = (start[pending] + probe) & self.mask
            stored = self.table[slot]
            found = stored == queries[pending]
            result[pending[found]] = self.voxel_of_slot[slot[found]]
            pending = pending[~(found | (stored == _EMPTY))]
        return result


def voxelize(means: Tensor, pc_range: Sequence[float], voxel_size: float) -> tuple[Tensor, tuple[int, int, int]]:
    """Voxel coordinates of Gaussian means, batch-prefixed, as GaussianFormer's spconv module makes them.

    means: (B, K, 3) metres. Returns coords (B*K, 4) int64 [b, x, y, z] with x = floor((mean - pc_min) /
    voxel_size), clamped into the grid, and the grid shape (X, Y, Z) = (pc_max - pc_min) / voxel_size
    (200 x 200 x 16 for the paper's range at 0.5 m).
    """
    lo = means.new_tensor(pc_range[:3])
    hi = means.new_tensor(pc_range[3:])
    shape = tuple(int(round(float(n))) for n in ((hi - lo) / voxel_size))
    idx = torch.floor((means.detach() - lo) / voxel_size).long()
    idx = torch.minimum(idx.clamp_min(0), torch.tensor(shape, device=means.device) - 1)
    b, k = means.shape[:2]
    batch = torch.arange(b, device=means.device).repeat_interleave(k)
    return torch.cat([batch[:, None], idx.reshape(b * k, 3)], dim=1), shape


def _linear_keys(coords: Tensor, shape: Sequence[int]) -> Tensor:
    x_size, y_size, z_size = shape
    b, x, y, z = coords.unbind(-1)
    return ((b * x_size + x) * y_size + y) * z_size + z


class SubMConv3d(nn.Module):
    """Submanifold 3D convolution (stride 1, 'same' padding) on rows with integer voxel coordinates.

    Args:
        in_channels, out_channels: Cin, Cout.
        kernel_size: k, odd (5 in GaussianFormer: 125 taps).
        bias: add a bias per output channel (GaussianFormer: no).
        pool: how rows sharing a voxel form its input, "first" (lowest row) or "mean" (see the module docstring).

    forward(features (M, Cin), coords (M, 4) int64 [b, x, y, z], shape (X, Y, Z)) -> (M, Cout); rows in one
    voxel get the same output. Weight: (Cout, k, k, k, Cin), spconv's layout.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 5, bias: bool = False,
                 pool: str = "first"):  # fmt: skip
        super().__init__()
        if kernel_size % 2 != 1:
            raise ValueError(f"kernel_size: expected an odd size, got {kernel_size}")
        if pool not in POOLS:
            raise ValueError(f"pool: expected one of {POOLS}, got {pool!r}")
        self.kernel_size, self.pool = kernel_size, pool
        k = kernel_size
        self.weight = nn.Parameter(torch.empty(out_channels, k, k, k, in_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # Xavier-uniform with the true fans (k³ Cin in, k³ Cout out); init's default would misread the layout.
        cout, k, cin = self.weight.shape[0], self.kernel_size, self.weight.shape[-1]
        bound = math.sqrt(6.0 / (k**3 * (cin + cout)))
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.zeros_(self.bias)

    def offsets(self, device=None) -> Tensor:
        """(k³, 3) int64 neighbour offsets in the weight's tap order (x slowest, z fastest)."""
        r = torch.arange(self.kernel_size, device=device) - self.kernel_size // 2
        return torch.cartesian_prod(r, r, r)

    def forward(self, features: Tensor, coords: Tensor, shape: Sequence[int]) -> Tensor:
        if features.dim() != 2 or coords.shape != (features.shape[0], 4):
            raise ValueError(f"features (M, Cin) and coords (M, 4): got {tuple(features.shape)} and "
                             f"{tuple(coords.shape)}")  # fmt: skip
        table = VoxelHashTable(_linear_keys(coords, shape))
        voxel_coords = coords[table.first_row]  # (V, 4)
        voxel_features = self._pool(features, table)  # (V, Cin)

        # Neighbour voxel of every voxel at every offset, -1 where empty or outside the grid.
        offsets = self.offsets(coords.device)  # (T, 3)
        neighbour = voxel_coords[None].repeat(offsets.shape[0], 1, 1)  # (T, V, 4)
        neighbour[..., 1:] += offsets[:, None]
        inside = ((neighbour[..., 1:] >= 0) & (neighbour[..., 1:] < torch.tensor(shape, device=coords.device))).all(-1)
        ids = torch.full(inside.shape, -1, dtype=torch.int64, device=coords.device)
        ids[inside] = table.lookup(_linear_keys(neighbour[inside], shape))

        # The rulebook: every (tap, centre, source) triple with an occupied neighbour, grouped by tap.
        tap, centre = torch.nonzero(ids >= 0, as_tuple=True)
        source = ids[tap, centre]
        counts = torch.bincount(tap, minlength=offsets.shape[0]).tolist()
        # Gather once, one GEMM per tap, scatter once (split / unbind keep the backward to one op each). Gathers
        # are index_select: its backward is an index_add, where a bracket index's is a much slower
        # accumulating index_put on CPU.
        gathered = voxel_features.index_select(0, source).split(counts)
        taps = self.weight.flatten(1, 3).permute(1, 2, 0).unbind(0)  # T x (Cin, Cout), in `offsets` order
        contributions = torch.cat([x @ w for x, w in zip(gathered, taps)])
        # Under autocast the products are half precision; the sum over up to k³ taps accumulates in float32.
        acc = torch.promote_types(contributions.dtype, torch.float32)
        out = contributions.new_zeros(table.num_voxels, self.weight.shape[0], dtype=acc)
        out = out.index_add(0, centre, contributions.to(acc))
        if self.bias is not None:
            out = out + self.bias
        return out.index_select(0, table.voxel_of_row)

    def _pool(self, features: Tensor, table: VoxelHashTable) -> Tensor:
        if self.pool == "first":
            return features.index_select(0, table.first_row)
        summed = features.new_zeros(table.num_voxels, features.shape[1]).index_add(0, table.voxel_of_row, features)
        counts = torch.bincount(table.voxel_of_row, minlength=table.num_voxels).clamp_min(1)
        return summed / counts[:, None].to(features.dtype)
