"""Hungarian matching against brute force, and the loss's normalisation and masking."""

import itertools

import torch

from sqs.model.box_coder import CODE_WEIGHTS, encode_boxes
from sqs.train.detection_loss import DetectionLoss, make_targets, sigmoid_focal_loss
from sqs.train.matcher import HungarianMatcher, focal_cost


def random_case(q, k, seed):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(q, 10, generator=g) * 2
    boxes = torch.randn(q, 10, generator=g) * 3
    labels = torch.randint(0, 10, (k,), generator=g)
    targets = torch.randn(k, 10, generator=g) * 3
    return logits, boxes, labels, targets


def brute_force(cost):
    """The cheapest injective assignment of the K columns to rows, by trying every one."""
    q, k = cost.shape
    best, best_rows = float("inf"), None
    for rows in itertools.permutations(range(q), k):
        total = sum(cost[r, c].item() for c, r in enumerate(rows))
        if total < best:
            best, best_rows = total, rows
    return best, best_rows


def test_matching_is_optimal_against_brute_force():
    matcher = HungarianMatcher()
    for seed in range(12):
        q, k = (6, 4) if seed % 2 else (5, 5)
        logits, boxes, labels, targets = random_case(q, k, seed)
        rows, cols = matcher(logits, boxes, labels, targets)
        cost = matcher.cost(logits, boxes, labels, targets)
        assert len(rows) == k and sorted(cols.tolist()) == list(range(k)) and len(set(rows.tolist())) == k
        best, _ = brute_force(cost)
        assert abs(cost[rows, cols].sum().item() - best) < 1e-4


def test_cost_terms_and_weights():
    logits, boxes, labels, targets = random_case(3, 2, 0)
    matcher = HungarianMatcher()
    cost = matcher.cost(logits, boxes, labels, targets)
    p = logits.sigmoid()
    w = torch.tensor(CODE_WEIGHTS)
    for qi in range(3):
        for ki in range(2):
            c = labels[ki]
            focal = 0.25 * (1 - p[qi, c]) ** 2 * -torch.log(p[qi, c]) - 0.75 * p[qi, c] ** 2 * -torch.log(1 - p[qi, c])
            l1 = (w * (boxes[qi] - targets[ki]).abs()).sum()
            torch.testing.assert_close(cost[qi, ki], 2.0 * focal + 0.25 * l1, rtol=1e-5, atol=1e-5)
    # An unknown velocity adds nothing: the cost equals the cost over the other eight numbers.
    unknown = targets.clone()
    unknown[:, 8:] = float("nan")
    known_part = 0.25 * (w[:8] * (boxes[:, None, :8] - targets[None, :, :8]).abs()).sum(-1)
    cls_part = 2.0 * focal_cost(logits, labels)
    torch.testing.assert_close(matcher.cost(logits, boxes, labels, unknown), cls_part + known_part)


def test_empty_cases():
    matcher = HungarianMatcher()
    logits, boxes, _, _ = random_case(4, 0, 1)
    rows, cols = matcher(logits, boxes, torch.zeros(0, dtype=torch.long), torch.zeros(0, 10))
    assert rows.numel() == 0 and cols.numel() == 0


class Output:
    def __init__(self, logits, boxes):
        self.logits, self.boxes, self.denoising = logits, boxes, None


def test_loss_of_a_perfect_match_is_the_background_focal_only():
    targets = [{"labels": torch.tensor([2]), "boxes": encode_boxes(torch.tensor([[1.0, 2.0, 0.5]]),
                                                                     torch.tensor([[2.0, 4.0, 1.5]]),
                                                                     torch.tensor([0.3]),
                                                                     torch.tensor([[float("nan"), 1.0]]))}]  # fmt: skip
    q = 3
    logits = torch.full((1, 1, q, 10), -8.0)
    logits[0, 0, 1, 2] = 8.0  # query 1 is sure it is class 2
    boxes = torch.zeros(1, 1, q, 10)
    boxes[0, 0, 1] = torch.nan_to_num(targets[0]["boxes"][0], nan=-5.0)  # exact wherever the target is known
    loss = DetectionLoss()(Output(logits, boxes), targets)
    assert loss["loss_bbox"].item() == 0.0  # the nan target number is masked, whatever the prediction there
    onehot = torch.zeros(q, 10)
    onehot[1, 2] = 1
    expected = 2.0 * sigmoid_focal_loss(logits[0, 0], onehot).sum() / 1
    torch.testing.assert_close(loss["loss_cls"], expected)
    torch.testing.assert_close(loss["loss"], expected)


def test_targets_keep_valid_boxes_in_range():
    boxes = {"centers": torch.tensor([[1.0, 1, 0], [60, 0, 0], [2, 2, 0], [3, 3, 0]]),
             "sizes": torch.ones(4, 3), "yaws": torch.zeros(4), "velocities": torch.zeros(4, 2),
             "labels": torch.tensor([0, 1, -1, 4])}  # fmt: skip
    t = make_targets(boxes, (-51.2, -51.2, -5, 51.2, 51.2, 3), num_lidar_pts=torch.tensor([3, 3, 3, 0]))
    assert t["labels"].tolist() == [0] and t["boxes"].shape == (1, 10)


def test_loss_without_boxes_is_background_focal_and_keeps_its_keys():
    logits = torch.randn(2, 1, 4, 10)
    empty = [{"labels": torch.zeros(0, dtype=torch.long), "boxes": torch.zeros(0, 10)}]
    loss = DetectionLoss()(Output(logits, torch.randn(2, 1, 4, 10)), empty)
    expected = sum(2.0 * sigmoid_focal_loss(logits[i, 0], torch.zeros(4, 10)).sum() for i in range(2))  # N_pos = 1
    torch.testing.assert_close(loss["loss"], expected)
    assert set(loss) == {"loss", "loss_cls", "loss_bbox", "loss_cls_dn", "loss_bbox_dn", "num_pos"}
    assert torch.isnan(loss["loss_cls_dn"]) and loss["num_pos"].item() == 1.0
