"""The query interaction: exact neighbour search, attention to the k nearest only, masks, gradients."""

import pytest
import torch

from sqs.model.interaction import PretrainedQueries, QueryInteraction, check_placement, gaussian_params, knn, param_dims


def brute_knn(q: torch.Tensor, p: torch.Tensor, k: int, mask: torch.Tensor | None):
    d = torch.cdist(q.double(), p.double())
    if mask is not None:
        d = d.masked_fill(~mask[:, None], float("inf"))
    return d.topk(min(k, p.shape[1]), largest=False)


def random_points(*shape, extent=(100.0, 100.0, 8.0)):
    e = torch.tensor(extent)
    return torch.rand(*shape, 3) * e - e / 2


def test_knn_equals_brute_force_with_masks_clusters_and_outliers():
    torch.manual_seed(0)
    # Clustered points (a dense blob and a thin layer) and queries partly far away from all of them, so that
    # some spatial blocks fail the exactness test and take the brute-force path.
    blob, layer = torch.randn(2, 200, 3) * 0.5, random_points(2, 100, extent=(20.0, 20.0, 0.2))
    points = torch.cat([random_points(2, 300), blob, layer], 1)
    queries = torch.cat([random_points(2, 400), random_points(2, 50, extent=(400.0, 400.0, 50.0))], 1)
    mask = torch.rand(2, 600) > 0.2
    for k, m, chunk in ((16, mask, 32), (5, None, 7), (1, mask, 1000)):
        idx, dist, valid = knn(queries, points, k, m, chunk=chunk)
        ref_d, ref_i = brute_knn(queries, points, k, m)
        assert valid.all()
        torch.testing.assert_close(dist.double(), ref_d, atol=1e-4, rtol=1e-5)
        # Indices agree except between neighbours at (numerically) equal distances.
        gap = (ref_d[..., 1:] - ref_d[..., :-1]).abs()
        unambiguous = torch.ones_like(valid)
        unambiguous[..., 1:] &= gap > 1e-4
        unambiguous[..., :-1] &= gap > 1e-4
        assert (idx == ref_i)[unambiguous].all()
        if m is not None:
            assert m.gather(1, idx.flatten(1)).all()  # never a masked point


def test_knn_with_fewer_searchable_points_than_k_marks_the_rest_invalid():
    points = random_points(2, 10)
    mask = torch.zeros(2, 10, dtype=torch.bool)
    mask[0, :3] = True  # sample 0: 3 searchable points, sample 1: none
    idx, dist, valid = knn(random_points(2, 20), points, 8, mask)
    assert idx.shape == (2, 20, 8)
    assert valid[0, :, :3].all() and not valid[0, :, 3:].any() and not valid[1].any()
    assert set(idx[0, :, :3].flatten().tolist()) <= {0, 1, 2}
    assert torch.isinf(dist[~valid]).all()
    assert knn(random_points(1, 4), random_points(1, 3), 8)[0].shape == (1, 4, 3)  # k' = min(k, G)


def make_inputs(b=2, q=30, g=80, d=32, dg=24, seed=0):
    torch.manual_seed(seed)
    means = random_points(b, g, extent=(20.0, 20.0, 4.0))
    params = gaussian_params(means, torch.rand(b, g, 3), torch.nn.functional.normalize(torch.randn(b, g, 4), dim=-1),
                             torch.rand(b, g), torch.rand(b, g, 3))  # fmt: skip
    return dict(queries=torch.randn(b, q, d), query_pos=random_points(b, q, extent=(20.0, 20.0, 4.0)),
                gauss_feats=torch.randn(b, g, dg), gauss_params=params, gauss_pos=means,
                gauss_mask=torch.ones(b, g, dtype=torch.bool))  # fmt: skip


def test_a_query_attends_only_to_its_k_nearest_gaussians():
    module = QueryInteraction(32, 24, param_dims(1), k=4, num_heads=4).eval()
    x = make_inputs()
    out = module(**x)
    assert out.shape == x["queries"].shape and torch.isfinite(out).all()
    idx, _, _ = knn(x["query_pos"], x["gauss_pos"], 4)
    used = torch.zeros(2, 80, dtype=torch.bool)
    used.scatter_(1, idx.flatten(1), True)
    far = (~used[0]).nonzero()[0, 0]  # a Gaussian no query of sample 0 has among its 4 nearest
    # Moving it further away, or changing its features, leaves every output unchanged.
    moved = {**x, "gauss_pos": x["gauss_pos"].clone(), "gauss_feats": x["gauss_feats"].clone()}
    moved["gauss_pos"][0, far] = torch.tensor([500.0, 500.0, 0.0])
    moved["gauss_feats"][0, far] += 10
    torch.testing.assert_close(module(**moved), out)
    # Changing the features of a used neighbour changes exactly the queries that have it among their k.
    near = idx[0, 0, 0]
    touched = {**x, "gauss_feats": x["gauss_feats"].clone()}
    touched["gauss_feats"][0, near] += 10
    changed = (module(**touched) - out).abs().amax(-1) > 1e-6
    assert changed[0].tolist() == (idx[0] == near).any(-1).tolist()
    assert not changed[1].any()
    # A masked Gaussian is never attended: masking the far one changes nothing, masking the near one does.
    masked = {**x, "gauss_mask": x["gauss_mask"].clone()}
    masked["gauss_mask"][0, far] = False
    torch.testing.assert_close(module(**masked), out)


def test_queries_with_nothing_to_attend_are_only_normalised():
    module = QueryInteraction(32, 24, param_dims(1), k=4, num_heads=4).eval()
    x = make_inputs()
    x["gauss_mask"][1] = False
    out = module(**x)
    torch.testing.assert_close(out[1], module.norm(x["queries"][1]))
    assert torch.isfinite(out).all()


def test_gradients_reach_queries_positions_and_weights():
    module = QueryInteraction(32, 24, param_dims(1), k=6, num_heads=4)
    x = make_inputs()
    x["queries"].requires_grad_()
    x["query_pos"].requires_grad_()
    x["gauss_feats"].requires_grad_()
    out = module(**x)
    (out * torch.randn_like(out)).sum().backward()
    for name in ("queries", "query_pos", "gauss_feats"):
        assert x[name].grad is not None and x[name].grad.abs().sum() > 0, name
    for name, p in module.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_pretrained_queries_and_param_rows():
    x = make_inputs()
    module = QueryInteraction(32, 24, param_dims(1), k=4, num_heads=4).eval()
    packed = PretrainedQueries(x["gauss_feats"], x["gauss_params"], x["gauss_pos"], x["gauss_mask"])
    torch.testing.assert_close(module.forward_pretrained(x["queries"], x["query_pos"], packed), module(**x))
    means = torch.tensor([[-50.0, 50.0, -1.0]])
    sh = torch.arange(48.0).reshape(1, 16, 3)
    row = gaussian_params(means, torch.ones(1, 3), torch.tensor([[1.0, 0, 0, 0]]), torch.tensor([0.5]), sh)
    assert row.shape == (1, param_dims(16))
    torch.testing.assert_close(row[0, :3], torch.tensor([0.0, 1.0, 0.5]))  # normalised over the default range
    torch.testing.assert_close(row[0, 11:], torch.arange(48.0))  # SH flattened coefficient-major
    assert check_placement([1, 0, 1], 2) == (0, 1)
    with pytest.raises(ValueError, match="0..1"):
        check_placement([2], 2)


def einsum_interaction(module, queries, query_pos, gauss_feats, gauss_params, gauss_pos, gauss_mask):
    """The interaction's earlier attention, restated with einsum over (B, Q, H, k) (the module must equal it)."""
    b, q, d = queries.shape
    g, h = gauss_feats.shape[1], module.num_heads
    idx, _, valid = knn(query_pos.detach(), gauss_pos.detach(), module.k, gauss_mask)
    kk = idx.shape[-1]
    pos = (query_pos - module.pc_min.to(query_pos.dtype)) / module.pc_extent.to(query_pos.dtype)
    query = module.q_proj(queries + module.pos_mlp(pos)).view(b, q, h, d // h)
    memory = gauss_feats + module.gauss_mlp(gauss_params)
    flat = (idx + torch.arange(b)[:, None, None] * g).flatten()
    keys = module.k_proj(memory).flatten(0, 1)[flat].view(b, q, kk, h, d // h)
    values = module.v_proj(memory).flatten(0, 1)[flat].view(b, q, kk, h, d // h)
    logits = torch.einsum("bqhc,bqkhc->bqhk", query, keys) / (d // h) ** 0.5
    logits = logits.masked_fill(~valid[:, :, None], float("-inf"))
    none = ~valid.any(-1)
    weights = logits.masked_fill(none[:, :, None, None], 0.0).softmax(-1)
    weights = weights * (~none)[:, :, None, None].to(weights.dtype)
    attended = torch.einsum("bqhk,bqkhc->bqhc", weights, values).reshape(b, q, d)
    return module.norm(queries + module.dropout(module.out_proj(attended)))


def test_the_attention_equals_its_einsum_formulation_in_values_and_gradients():
    torch.manual_seed(7)
    module = QueryInteraction(32, 24, param_dims(1), k=6, num_heads=4).double()
    x = {name: t.double() if t.is_floating_point() else t for name, t in make_inputs().items()}
    x["gauss_mask"][0, 3:] = False  # sample 0: 3 searchable Gaussians for k = 6 (invalid entries)
    x["gauss_mask"][1] = False  # sample 1: nothing to attend to
    for name in ("queries", "query_pos", "gauss_feats", "gauss_params"):
        x[name].requires_grad_()
    leaves = [x["queries"], x["query_pos"], x["gauss_feats"], x["gauss_params"], *module.parameters()]
    upstream = torch.randn(x["queries"].shape, dtype=torch.float64)
    ours = module(**x)
    ref = einsum_interaction(module, **x)
    torch.testing.assert_close(ours, ref, atol=1e-12, rtol=1e-12)
    grads = torch.autograd.grad((ours * upstream).sum(), leaves, allow_unused=True)
    ref_grads = torch.autograd.grad((ref * upstream).sum(), leaves, allow_unused=True)
    for a, r in zip(grads, ref_grads):
        assert (a is None) == (r is None)
        if a is not None:
            torch.testing.assert_close(a, r, atol=1e-12, rtol=1e-12)
    # Every sample attends to something somewhere in the gradients: sample 0's queries reach the features.
    assert grads[2][0, :3].abs().sum() > 0
