"""GridMask (sqs/model/grid_mask.py) as SparseBEV's `models/utils.py` builds it: the mask of a draw by hand, its
period and masked share, the probability of masking, one mask over every normalised image, off at test time."""

import dataclasses

import pytest
import torch

from sqs.model.detector import SparseBEVDetector
from sqs.model.detector_config import PRESETS
from sqs.model.grid_mask import GridDraw, GridMask, draw_grid, grid_mask


def test_a_draw_gives_the_hand_computed_mask():
    """8 x 8 image, d = 4, s_y = s_x = 1, ratio 0.5 -> l = 2. The 12 x 12 canvas has bands at rows 1-2, 5-6,
    9-10 (3 = 12 // 4 of them); its centre starts at row 2, so the image's band rows are 0, 3, 4, 7 (canvas
    2, 5, 6, 9), and so are its band columns. Kept: a band row or a band column; masked: the 4 x 4 cells
    {1, 2, 5, 6}^2, a quarter of the image."""
    mask = grid_mask(8, 8, 0.5, GridDraw(4, 1, 1))
    band = torch.tensor([1, 0, 0, 1, 1, 0, 0, 1], dtype=torch.bool)
    expected = (band[:, None] | band[None, :]).float()
    assert torch.equal(mask, expected)
    assert mask.numel() - mask.sum() == 16


@pytest.mark.parametrize(("d", "start"), [(5, 0), (7, 3), (12, 11)])
def test_the_mask_repeats_with_period_d_and_masks_the_cells_between_bands(d, start):
    h, w = 60, 90
    mask = grid_mask(h, w, 0.5, GridDraw(d, start, start))
    band = min(max(int(d * 0.5 + 0.5), 1), d - 1)
    rows, cols = mask.min(1).values, mask.min(0).values  # 1 where the whole row / column is a band
    inner = slice(d, h - d)  # away from the canvas ends, where the last band may be cut
    assert torch.equal(rows[inner][:-d], rows[inner][d:])
    assert torch.equal(cols[d : w - d][:-d], cols[d : w - d][d:])
    # masked share = (share of non-band rows) x (share of non-band columns), each about (d - l) / d
    share = float(1 - mask.mean())
    assert share == pytest.approx(float((1 - rows.mean()) * (1 - cols.mean())), abs=1e-6)
    assert abs(float(1 - rows.mean()) - (d - band) / d) < 2 * d / h


def test_draws_follow_sparsebevs_ranges():
    g = torch.Generator().manual_seed(0)
    draws = [draw_grid(16, g) for _ in range(2000)]
    assert {x.period for x in draws} == set(range(2, 16))  # randint(2, h)
    assert all(0 <= x.start_y < x.period and 0 <= x.start_x < x.period for x in draws)


def test_it_masks_with_probability_prob_in_training_only():
    torch.manual_seed(0)
    x = torch.randn(3, 3, 24, 40)
    gm = GridMask(0.5, 0.7).train()
    masked = sum(not torch.equal(gm(x), x) for _ in range(1000))
    assert 0.65 * 1000 < masked < 0.75 * 1000
    gm.eval()
    assert all(gm(x) is x for _ in range(50))
    assert GridMask(0.5, 0.0).train()(x) is x


def test_the_detector_masks_every_normalised_training_image_with_one_mask():
    """The backbone's input: the normalised images with one mask's zeros in all B N of them in training; the
    normalised images unchanged in eval mode."""
    cfg = dataclasses.replace(PRESETS["tiny"], grid_mask_prob=1.0)
    assert PRESETS["paper"].grid_mask_prob == 0.7 and PRESETS["paper_r101"].grid_mask_ratio == 0.5
    model = SparseBEVDetector(cfg)
    seen = []
    model.backbone.register_forward_pre_hook(lambda module, args: seen.append(args[0].clone()))
    images = torch.randint(1, 255, (2, 3, 32, 48, 3), dtype=torch.uint8)
    plain = model.normalise(images)
    torch.manual_seed(3)
    model.train().encode_images(images)
    model.eval().encode_images(images)
    trained, evaluated = seen
    assert torch.equal(evaluated, plain)
    kept = trained != 0
    assert 0 < (~kept).sum() < kept.numel()
    assert torch.equal(kept, kept[:1].expand_as(kept))  # the same pixels in every image and channel
    assert torch.equal(trained[kept], plain[kept])
    assert PRESETS["demo"].grid_mask_prob == 0.0 and SparseBEVDetector(PRESETS["tiny"]).image_mask is None
