"""Submanifold sparse conv: the hash table, and equality with a dense conv3d on the occupied sites."""

import pytest
import torch
import torch.nn.functional as F

from sqs.model.sparse_conv import SubMConv3d, VoxelHashTable, voxelize

SHAPE = (9, 8, 6)


def _random_sites(batch: int, count: int, seed: int, unique: bool) -> torch.Tensor:
    """(M, 4) int64 [b, x, y, z] in SHAPE, with or without repeated voxels."""
    g = torch.Generator().manual_seed(seed)
    cells = SHAPE[0] * SHAPE[1] * SHAPE[2]
    rows = []
    for b in range(batch):
        if unique:
            flat = torch.randperm(cells, generator=g)[:count]
        else:
            flat = torch.randint(0, cells // 4, (count,), generator=g)
        x, rest = flat // (SHAPE[1] * SHAPE[2]), flat % (SHAPE[1] * SHAPE[2])
        rows.append(torch.stack([torch.full_like(flat, b), x, rest // SHAPE[2], rest % SHAPE[2]], 1))
    return torch.cat(rows)


def _dense_reference(conv: SubMConv3d, voxel_feats: torch.Tensor, coords: torch.Tensor, batch: int) -> torch.Tensor:
    """Scatter voxel features into a dense grid, run F.conv3d, read the outputs back at `coords`."""
    grid = voxel_feats.new_zeros(batch, voxel_feats.shape[1], *SHAPE)
    b, x, y, z = coords.unbind(1)
    grid[b, :, x, y, z] = voxel_feats
    weight = conv.weight.permute(0, 4, 1, 2, 3)  # spconv (Cout, kx, ky, kz, Cin) -> conv3d (Cout, Cin, kx, ky, kz)
    out = F.conv3d(grid, weight, conv.bias, padding=conv.kernel_size // 2)
    return out[b, :, x, y, z]


@pytest.mark.parametrize("kernel_size", [3, 5])
def test_equals_dense_conv3d_on_occupied_sites(kernel_size):
    torch.manual_seed(0)
    coords = _random_sites(batch=2, count=60, seed=1, unique=True)
    feats = torch.randn(coords.shape[0], 5, dtype=torch.float64, requires_grad=True)
    conv = SubMConv3d(5, 7, kernel_size, bias=True).double()
    with torch.no_grad():
        conv.bias.normal_()
    out = conv(feats, coords, SHAPE)
    ref = _dense_reference(conv, feats, coords, batch=2)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    # Gradients too: wrt the features and the weight.
    grad = torch.randn_like(out)
    g_sparse = torch.autograd.grad(out, (feats, conv.weight), grad)
    g_dense = torch.autograd.grad(ref, (feats, conv.weight), grad)
    for a, b in zip(g_sparse, g_dense):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("pool", ["first", "mean"])
def test_duplicates_share_one_voxel_feature(pool):
    torch.manual_seed(0)
    coords = _random_sites(batch=2, count=80, seed=2, unique=False)  # many rows per voxel
    feats = torch.randn(coords.shape[0], 4, dtype=torch.float64)
    conv = SubMConv3d(4, 6, 5, pool=pool).double()
    out = conv(feats, coords, SHAPE)

    keys = [tuple(c) for c in coords.tolist()]
    voxels = sorted(set(keys), key=keys.index)  # in order of first appearance
    members = {v: [i for i, k in enumerate(keys) if k == v] for v in voxels}
    pooled = torch.stack([feats[members[v][0]] if pool == "first" else feats[members[v]].mean(0) for v in voxels])
    ref = _dense_reference(conv, pooled, torch.tensor(voxels), batch=2)
    for j, v in enumerate(voxels):
        for i in members[v]:
            torch.testing.assert_close(out[i], ref[j], rtol=1e-12, atol=1e-12)
    assert any(len(m) > 1 for m in members.values())
    # Gradients through the pooling and the per-row read-back equal the reference's (rows -> their voxel's output).
    feats.requires_grad_()
    out = conv(feats, coords, SHAPE)
    pooled = torch.stack([feats[members[v][0]] if pool == "first" else feats[members[v]].mean(0) for v in voxels])
    ref = _dense_reference(conv, pooled, torch.tensor(voxels), batch=2)[[voxels.index(k) for k in keys]]
    grad = torch.randn_like(out)
    for a, r in zip(torch.autograd.grad(out, (feats, conv.weight), grad), torch.autograd.grad(ref, (feats, conv.weight),
                                                                                            grad)):  # fmt: skip
        torch.testing.assert_close(a, r, rtol=1e-10, atol=1e-12)


def test_hash_table_maps_keys_to_dense_ids():
    g = torch.Generator().manual_seed(3)
    keys = torch.randint(0, 2**37, (300,), generator=g)
    keys = torch.cat([keys, keys[:100]])  # 100 duplicates
    table = VoxelHashTable(keys)
    assert table.num_voxels == keys[:300].unique().numel()
    ids = table.voxel_of_row
    assert ids.min() == 0 and ids.max() == table.num_voxels - 1
    assert torch.equal(ids[300:], ids[:100])  # a duplicate maps to its key's voxel
    assert torch.equal(keys[table.first_row][ids], keys)  # first_row is a row of that voxel...
    assert torch.all(table.first_row[ids] <= torch.arange(400))  # ...the lowest one
    assert torch.equal(table.lookup(keys), ids)
    absent = torch.tensor([2**37 + 5, 2**37 + 6])
    assert table.lookup(absent).tolist() == [-1, -1]


def test_voxelize_matches_gaussianformer_grid():
    pc_range = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
    means = torch.tensor([[[-50.0, -50.0, -5.0], [0.1, -0.1, 0.0], [49.99, 49.99, 2.99], [50.0, 50.0, 3.0]]])
    coords, shape = voxelize(means, pc_range, 0.5)
    assert shape == (200, 200, 16)
    assert coords.tolist() == [[0, 0, 0, 0], [0, 100, 99, 10], [0, 199, 199, 15], [0, 199, 199, 15]]
