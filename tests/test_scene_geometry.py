"""The floors and the Gaussians' geometry measures (sqs/eval/scene_geometry.py) on hand-built cases."""

import math

import pytest
import torch

from sqs.eval import scene_geometry as sg

RANGE = (-4.0, -4.0, -2.0, 4.0, 4.0, 2.0)  # 16 x 16 x 8 voxels of 0.5 m


def test_roc_auc_equals_the_hand_counted_pairs_with_ties_counting_half():
    # Positives 0.35 and 0.8 against negatives 0.1 and 0.4: 3 of 4 pairs ordered -> 0.75.
    assert sg.roc_auc(torch.tensor([0.1, 0.4, 0.35, 0.8]), torch.tensor([0, 0, 1, 1])) == pytest.approx(0.75)
    # Positive 1.0 ties the negative (1/2), positive 2.0 beats it (1) -> 0.75.
    assert sg.roc_auc(torch.tensor([1.0, 1.0, 2.0]), torch.tensor([0, 1, 1])) == pytest.approx(0.75)
    assert math.isnan(sg.roc_auc(torch.tensor([1.0, 2.0]), torch.tensor([1, 1])))


def test_on_a_constant_scene_the_per_pixel_median_is_exact_and_no_render_can_beat_it():
    train = torch.full((5, 2, 3, 4), 12.0)
    train[:, :, 0] = 0  # no returns on the top row: those pixels fall back to the overall median
    median = sg.per_pixel_median_depth(train)
    assert torch.equal(median, torch.full((2, 3, 4), 12.0))
    assert sg.depth_errors(median.expand(3, 2, 3, 4), torch.full((3, 2, 3, 4), 12.0)) == {"l1": 0.0, "abs_rel": 0.0}
    assert sg.best_constant_depth(train) == 12.0


def test_the_per_pixel_median_takes_each_pixels_own_returns():
    train = torch.tensor([[[[1.0, 0.0]]], [[[3.0, 5.0]]], [[[2.0, 0.0]]]])  # (S=3, N=1, 1, 2)
    assert sg.per_pixel_median_depth(train).tolist() == [[[2.0, 5.0]]]
    errors = sg.depth_errors(torch.tensor([[2.0, 5.0]]), torch.tensor([[4.0, 0.0]]))  # second pixel: no return
    assert errors == {"l1": 2.0, "abs_rel": 0.5}


def test_constant_colour_and_psnr():
    rgb = torch.zeros(2, 1, 2, 2, 3)
    rgb[0] = 1.0
    assert sg.best_constant_colour(rgb).tolist() == [0.5, 0.5, 0.5]
    assert sg.psnr_db(torch.full_like(rgb, 0.5), rgb) == pytest.approx(-10 * math.log10(0.25))


def test_coverage_reads_the_alpha_and_the_shown_depth_where_the_lidar_has_returns():
    # Three pixels with returns (10, 20, 40 m), one without; alpha 0.5 / 1 / 0.5 and accumulated depths that match
    # the returns: what the half-opaque pixels show lies twice as far, the opaque one on its surface.
    target = torch.tensor([10.0, 20.0, 40.0, 0.0])
    alpha = torch.tensor([0.5, 1.0, 0.5, 0.9])
    out = sg.coverage(target.clone(), alpha, target)
    assert out == {"alpha_median": 0.5, "shown_depth_ratio": 2.0}
    assert all(v != v for v in sg.coverage(target, alpha, torch.zeros(4)).values())  # NaN without returns


def test_position_spread_is_the_rms_distance_from_the_mean_position():
    means = torch.zeros(2, 3, 3)
    means[0, :, 0], means[1, :, 0] = 1.0, -1.0  # every Gaussian 1 m either side of its average
    assert sg.position_spread(means) == pytest.approx(1.0)
    assert sg.position_spread(torch.ones(4, 3, 3)) == 0.0


def plane_grid() -> torch.Tensor:
    """The z = -1.0 .. -0.5 m voxel layer (index 2) occupied: a ground plane."""
    grid = torch.zeros(sg.grid_shape(RANGE), dtype=torch.bool)
    grid[:, :, 2] = True
    return grid


def test_surface_share_on_a_plane_by_hand():
    means = torch.tensor([[0.1, 0.2, -0.8],  # in the plane's layer
                          [1.0, 1.0, -0.3],  # the layer above: within one voxel
                          [0.0, 0.0, 1.2],  # three layers above
                          [9.0, 0.0, -0.8]])  # outside the grid  # fmt: skip
    assert sg.near_surface(means, plane_grid(), RANGE).tolist() == [True, True, False, False]
    opacities = torch.tensor([1.0, 1.0, 2.0, 4.0])
    assert sg.surface_share(means, opacities, plane_grid(), RANGE) == pytest.approx(2 / 8)
    assert sg.surface_share(means, opacities, plane_grid(), RANGE, reach=0) == pytest.approx(1 / 8)


def test_surface_grid_from_lidar_returns_voxelises_the_unprojected_points():
    k = torch.tensor([[[10.0, 0, 2.0], [0, 10.0, 2.0], [0, 0, 1]]])
    depth = torch.zeros(1, 4, 4)
    depth[0, 1, 3] = 2.0  # pixel centre (3.5, 1.5): x = (3.5 - 2) / 10 * 2 = 0.3, y = (1.5 - 2) / 10 * 2 = -0.1
    points = sg.unproject_depth(depth, k, torch.eye(4)[None])
    assert points.tolist() == [pytest.approx([0.3, -0.1, 2.0])]
    grid = sg.surface_grid(None, depth, k, torch.eye(4)[None], (-1.0, -1.0, -1.0, 3.0, 3.0, 3.0))
    assert torch.nonzero(grid).tolist() == [[2, 1, 6]]
    labels = torch.zeros(8, 8, 8, dtype=torch.uint8)
    labels[1, 2, 3], labels[4, 4, 4] = 7, 255  # 255 is SurroundOcc's noise label, not a surface
    assert torch.nonzero(sg.surface_grid(labels, depth, k, torch.eye(4)[None], RANGE)).tolist() == [[1, 2, 3]]


def test_a_probe_finds_the_plane_from_positions_but_not_from_noise():
    g = torch.Generator().manual_seed(0)
    lo, hi = torch.tensor(RANGE[:3]), torch.tensor(RANGE[3:])
    train, val = (lo + torch.rand(n, 3, generator=g) * (hi - lo) for n in (2000, 1000))
    grid = plane_grid()
    y_train, y_val = sg.near_surface(train, grid, RANGE), sg.near_surface(val, grid, RANGE)
    # A slab in z is a quadratic set: the position features' z and z² separate it.
    assert sg.probe_auc(sg.position_features(train, RANGE), y_train, sg.position_features(val, RANGE),
                        y_val) > 0.99  # fmt: skip
    noise = sg.probe_auc(torch.randn(2000, 4, generator=g), y_train, torch.randn(1000, 4, generator=g), y_val)
    assert abs(noise - 0.5) < 0.07


def test_surface_grids_lie_on_surroundoccs_grid_whatever_the_models_range():
    labels = torch.zeros(200, 200, 16, dtype=torch.uint8)
    labels[100, 100, 6] = 17  # x, y in [0, 0.5), z in [-2.0, -1.5) m
    grid = sg.surface_grid(labels, None, None, None)
    assert sg.near_surface(torch.tensor([[0.2, 0.3, -1.8], [0.2, 0.3, -0.2]]), grid).tolist() == [True, False]
