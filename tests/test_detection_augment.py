"""SparseBEV's detection augmentations keep images, cameras and boxes consistent, in every frame."""

import math

import numpy as np
import pytest
import torch

from sqs.model.box_coder import decode_boxes, encode_boxes
from sqs.model.deformable import lidar_to_image
from sqs.train.detection_augment import augment, draw_image_transform, transform_bev
from sqs.train.finetune_detection_config import DetectionAugmentConfig

SOURCE_HW, STORED_HW, FINAL_HW = (90, 160), (45, 80), (24, 64)  # a tenth of nuScenes and SparseBEV's sizes
CFG = DetectionAugmentConfig(enabled=True, resize=(0.38, 0.55), source_hw=SOURCE_HW, final_hw=FINAL_HW)


def cameras(frames: int = 2):
    """Two cameras per frame (forward, left) at the ego's place in each frame, which drives forward 2 m/frame:
    intrinsics (M, 3, 3) for the stored size, cam2lidar (M, 4, 4), M = frames x 2, frame-major."""
    f = 40.0 * STORED_HW[1] / 80
    K = torch.tensor([[f, 0, STORED_HW[1] / 2], [0, f, STORED_HW[0] / 2], [0, 0, 1.0]], dtype=torch.float64)
    forward = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=torch.float64)
    left = torch.tensor([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=torch.float64)
    intrinsics, cam2lidar = [], []
    for t in range(frames):
        for rot in (forward, left):
            pose = torch.eye(4, dtype=torch.float64)
            pose[:3, :3], pose[0, 3] = rot, -2.0 * t
            intrinsics.append(K)
            cam2lidar.append(pose)
    return torch.stack(intrinsics), torch.stack(cam2lidar)


def box_corners(code: torch.Tensor) -> torch.Tensor:
    """(K, 10) metric code -> (K, 8, 3) corners."""
    centers, sizes, yaws, _ = decode_boxes(code)
    signs = torch.tensor([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], dtype=code.dtype)
    local = signs * torch.stack([sizes[:, 1], sizes[:, 0], sizes[:, 2]], -1)[:, None]  # (l, w, h) on x, y, z
    c, s = yaws.cos()[:, None], yaws.sin()[:, None]
    x, y = c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]
    return centers[:, None] + torch.stack([x, y, local[..., 2]], -1)


def project(points, intrinsics, cam2lidar):
    """(P, 3) -> (M, P, 2) pixels and (M, P) depth."""
    lidar2img = lidar_to_image(intrinsics[None], cam2lidar[None])[0]
    cam = torch.einsum("mij,pj->mpi", lidar2img[..., :3], points) + lidar2img[:, None, :, 3]
    return cam[..., :2] / cam[..., 2:], cam[..., 2]


BOXES = encode_boxes(torch.tensor([[12.0, 1.0, 0.0], [3.0, 9.0, 0.5]], dtype=torch.float64),
                     torch.tensor([[2.0, 4.5, 1.6], [0.8, 0.8, 1.8]], dtype=torch.float64),
                     torch.tensor([0.4, -1.2], dtype=torch.float64),
                     torch.tensor([[3.0, -1.0], [float("nan")] * 2], dtype=torch.float64))  # fmt: skip


@pytest.mark.parametrize("seed", range(6))
def test_a_box_corner_lands_where_the_augmented_cameras_see_the_augmented_box(seed):
    intrinsics, cam2lidar = cameras()
    item = {"images": torch.zeros(4, *STORED_HW, 3, dtype=torch.uint8), "intrinsics": intrinsics,
            "cam2lidar": cam2lidar, "targets": {"labels": torch.tensor([0, 8]), "boxes": BOXES}}  # fmt: skip
    rng = np.random.default_rng(seed)
    t = draw_image_transform(CFG, np.random.default_rng(seed))
    out = augment(item, CFG, rng)
    assert out["images"].shape == (4, *FINAL_HW, 3)
    before, depth = project(box_corners(BOXES).reshape(-1, 3), intrinsics, cam2lidar)
    after, depth_after = project(box_corners(out["targets"]["boxes"]).reshape(-1, 3), out["intrinsics"],
                                 out["cam2lidar"])  # fmt: skip
    # the image transform alone, on the original pixels: scale to the resized size, crop, maybe flip
    sx, sy = t.new_hw[1] / STORED_HW[1], t.new_hw[0] / STORED_HW[0]
    u, v = before[..., 0] * sx - t.crop_xy[0], before[..., 1] * sy - t.crop_xy[1]
    if t.flip:
        u = FINAL_HW[1] - u
    front = depth > 0.1
    torch.testing.assert_close(after[front], torch.stack([u, v], -1)[front], atol=1e-6, rtol=1e-9)
    # the BEV scale is seen as a depth scale, nothing else
    ratio = depth_after[front] / depth[front]
    assert torch.allclose(ratio, ratio[0].expand_as(ratio)) and 0.95 <= ratio[0] <= 1.05


def test_image_content_follows_the_intrinsics():
    intrinsics, cam2lidar = cameras(1)
    images = torch.zeros(2, *STORED_HW, 3, dtype=torch.uint8)
    images[:, 20:24, 60:64] = 255  # a bright square, pixels [60, 64) x [20, 24)
    item = {"images": images, "intrinsics": intrinsics, "cam2lidar": cam2lidar,
            "targets": {"labels": torch.zeros(0, dtype=torch.long), "boxes": BOXES[:0]}}  # fmt: skip
    for seed in range(8):
        t = draw_image_transform(CFG, np.random.default_rng(seed))
        out = augment(item, CFG, np.random.default_rng(seed))
        # the square's centre, (62, 22), through the pixel map the intrinsics got: K' K^-1
        a = out["intrinsics"][0] @ torch.linalg.inv(intrinsics[0])
        u, v, _ = (a @ torch.tensor([62.0, 22.0, 1.0], dtype=torch.float64)).tolist()
        image = out["images"][0, ..., 0].float()
        if not (2 <= u < FINAL_HW[1] - 2 and 2 <= v < FINAL_HW[0] - 2):
            continue  # cropped away in this draw
        ys, xs = torch.nonzero(image > 128, as_tuple=True)
        assert abs((xs.float() + 0.5).mean() - u) < 0.6 and abs((ys.float() + 0.5).mean() - v) < 0.6, (seed, t)


def test_test_time_transform_is_the_centred_cover_and_bev_keeps_nan_velocities():
    t = draw_image_transform(CFG, None)
    # the smallest cover: max(24 / 90, 64 / 160) = 0.4 -> 36 x 64, the bottom 24 rows, all 64 columns
    assert t.new_hw == (36, 64) and t.crop_xy == (0, 12) and not t.flip
    boxes, cams = transform_bev(BOXES, torch.eye(4, dtype=torch.float64)[None], math.pi / 2, 2.0)
    centers, sizes, yaws, vel = decode_boxes(boxes)
    torch.testing.assert_close(centers[0], torch.tensor([-2.0, 24.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(sizes[0], torch.tensor([4.0, 9.0, 3.2], dtype=torch.float64))
    torch.testing.assert_close(vel[0], torch.tensor([2.0, 6.0], dtype=torch.float64))
    assert torch.isnan(vel[1]).all() and abs(yaws[0] - (0.4 + math.pi / 2)) < 1e-9


def test_a_shard_holding_the_test_time_crop_passes_through_the_test_time_transform():
    from sqs.data.images import ResizeCrop
    from sqs.train.detection_augment import transform_images

    rc = ResizeCrop.fit(900, 1600, 256, 704)  # what ingest stores: scale 0.44, the bottom 256 rows
    stored_from_source = torch.tensor([[rc.scale, 0, -rc.crop_x], [0, rc.scale, -rc.crop_y], [0, 0, 1.0]],
                                      dtype=torch.float64)  # fmt: skip
    cfg = DetectionAugmentConfig(enabled=True)
    images = torch.randint(0, 256, (1, 256, 704, 3), dtype=torch.uint8)
    K = torch.tensor([[[560.0, 0, 352], [0, 560, 100], [0, 0, 1]]], dtype=torch.float64)
    for given in (stored_from_source, None):  # None: ingest's own resize and crop
        out, K2 = transform_images(images, K, draw_image_transform(cfg, None), cfg.source_hw, given)
        assert torch.equal(out, images) and torch.equal(K2, K)


def test_exported_gaussians_move_with_the_world():
    from sqs.train.detection_augment import bev_matrix, transform_gaussians

    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    g = {"means": rng.normal(size=(5, 3)).astype(np.float32), "scales": np.abs(rng.normal(size=(5, 3))),
         "quats": q, "feats": np.ones((5, 8))}  # fmt: skip
    out = transform_gaussians(g, 0.3, 1.05)
    m = bev_matrix(0.3, 1.05).numpy()
    np.testing.assert_allclose(out["means"], g["means"] @ m[:3, :3].T, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out["scales"], g["scales"] * 1.05, rtol=1e-6)

    def rotation(q):  # (w, x, y, z) -> 3 x 3
        w, x, y, z = q
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])  # fmt: skip

    for before, after in zip(q, out["quats"]):  # each Gaussian's axes rotate with the world about z
        np.testing.assert_allclose(rotation(after), m[:3, :3] / 1.05 @ rotation(before), atol=1e-6)
    assert out["feats"] is g["feats"]


# -- the shards the augmentation crops from: the source, or a cover of it (issue 28 item 1) ----------------------

PAPER_CFG = DetectionAugmentConfig(enabled=True)  # SparseBEV R50: 0.38-0.55 of 900 x 1600, crop 256 x 704
SOURCE_K = torch.tensor([[1266.0, 0, 816], [0, 1266, 491], [0, 0, 1]], dtype=torch.float64)  # a nuScenes front camera


def source_image(seed: int = 0) -> np.ndarray:
    """A smooth 900 x 1600 RGB image with no zero pixel (20..235), so a zero row can only be padding."""
    import cv2

    coarse = np.random.default_rng(seed).integers(20, 236, (18, 32, 3)).astype(np.uint8)
    return cv2.resize(coarse, (1600, 900), interpolation=cv2.INTER_LINEAR)


def ingested(image: np.ndarray, stored_hw) -> tuple[torch.Tensor, torch.Tensor]:
    """What ingest stores for `image` at image_size `stored_hw` (sqs/data/images.py, ingest's own resize and crop),
    with its intrinsics: (1, h, w, 3) uint8, (1, 3, 3)."""
    from sqs.data.images import ResizeCrop, resize_crop

    rc = ResizeCrop.fit(900, 1600, *stored_hw)
    stored = resize_crop(image, 900, 1600, rc)
    return torch.from_numpy(stored)[None], torch.from_numpy(rc.intrinsics(SOURCE_K.numpy()))[None]


def transform_at(ratio: float, x_share: float, cfg=PAPER_CFG):
    """SparseBEV's draw with its resize fixed to `ratio` and its crop column at `x_share` of the range."""
    from sqs.train.detection_augment import ImageTransform

    (h, w), (fh, fw) = cfg.source_hw, cfg.final_hw
    new_h, new_w = int(h * ratio), int(w * ratio)
    return ImageTransform((new_h, new_w), (int(x_share * max(0, new_w - fw)), new_h - fh), (fh, fw), False)


def from_source(image: np.ndarray, t) -> tuple[torch.Tensor, torch.Tensor]:
    """SparseBEV's RandomTransformImage on the source itself: one resample of the 900 x 1600 image."""
    from sqs.train.detection_augment import transform_images

    return transform_images(torch.from_numpy(image)[None], SOURCE_K[None], t, (900, 1600),
                            torch.eye(3, dtype=torch.float64))  # fmt: skip


def test_the_covers_of_sparsebevs_ranges_by_hand():
    """R50: the highest crop row is that of resize 0.38, (int(900 x 0.38) - 256) / 0.38 = 226.3 source rows from
    the top; 6 rows of margin, at scale 0.55: ceil((900 - 226.3 + 6) x 0.55) = 374 rows of 880. R101 (0.76-1.1,
    512 x 1408): the same top row, at the source's own scale: 680 x 1600."""
    from sqs.train.detection_augment import cover_hw, covers

    assert cover_hw(PAPER_CFG) == (374, 880)
    assert cover_hw(DetectionAugmentConfig(enabled=True, resize=(0.76, 1.1), final_hw=(512, 1408))) == (680, 1600)
    assert not covers((256, 704), PAPER_CFG) and not covers((373, 880), PAPER_CFG)
    assert not covers((374, 704), PAPER_CFG)  # a narrower store lacks the outer columns


@pytest.mark.parametrize("ratio", [0.38, 0.40, 0.42, 0.44, 0.47, 0.50, 0.55])  # below, at and above 0.44
def test_a_training_crop_from_the_cover_has_no_band_the_source_did_not_provide(ratio):
    from sqs.train.detection_augment import cover_hw, transform_images

    image = source_image()
    stored, stored_K = ingested(image, cover_hw(PAPER_CFG))
    for x_share in (0.0, 0.5, 1.0):
        t = transform_at(ratio, x_share)
        out, K = transform_images(stored, stored_K, t, (900, 1600))
        want, want_K = from_source(image, t)
        rows_with_content = out[0].amax(dim=(1, 2)) > 0
        assert rows_with_content.all(), (ratio, x_share, int((~rows_with_content).sum()))
        # what SparseBEV's crop pads (the columns right of a resized image narrower than 704) is padded here too
        assert torch.equal(out[0].amax(dim=(0, 2)) > 0, want[0].amax(dim=(0, 2)) > 0)
        diff = (out.float() - want.float()).abs()
        assert diff.mean() < 1.0 and diff.max() <= 12, (ratio, float(diff.mean()), float(diff.max()))
        torch.testing.assert_close(K, want_K, atol=1.0, rtol=0)  # each a whole-pixel crop of its own map


def test_a_test_time_crop_store_crops_a_black_band_for_small_resizes():
    """What the cover prevents: the 256 x 704 test-time crop holds source rows from 900 - 256 / 0.44 = 318.2 down; a
    0.38 draw crops from row 226.3, so its top (318.2 - 226.3) x 0.38 = 35 rows come out zero."""
    from sqs.train.detection_augment import transform_images

    stored, stored_K = ingested(source_image(), (256, 704))
    out, _ = transform_images(stored, stored_K, transform_at(0.38, 0.5), (900, 1600))
    zero_rows = int((out[0].amax(dim=(1, 2)) == 0).sum())
    assert 34 <= zero_rows <= 36


def test_the_test_time_transform_of_the_source_is_the_shards_crop():
    image = source_image(1)
    want, want_K = ingested(image, (256, 704))
    out, K = from_source(image, draw_image_transform(PAPER_CFG, None))
    assert out.shape == want.shape
    torch.testing.assert_close(K, want_K, atol=1e-9, rtol=0)
    assert (out.float() - want.float()).abs().mean() < 1.0  # cv2's area resize vs ingest's bilinear warp


@pytest.mark.parametrize("seed", range(4))
def test_box_corners_land_where_they_would_in_the_source_augmented(seed):
    """Through the cameras of a crop from the cover, box corners land on the pixels SparseBEV's transform of the
    source puts them: u' = u new_w / 1600 - x0, v' = v new_h / 900 - y0 (u, v: the source camera's pixels)."""
    from sqs.train.detection_augment import cover_hw, transform_images

    rng = np.random.default_rng(seed)
    t = transform_at(float(rng.uniform(0.38, 0.55)), float(rng.uniform()))
    stored, stored_K = ingested(source_image(), cover_hw(PAPER_CFG))
    cam2lidar = torch.eye(4, dtype=torch.float64)
    cam2lidar[:3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=torch.float64)  # forward
    _, K = transform_images(stored, stored_K, t, (900, 1600))
    corners = box_corners(BOXES).reshape(-1, 3)
    src, depth = project(corners, SOURCE_K[None], cam2lidar[None])
    after, _ = project(corners, K, cam2lidar[None])
    u = src[..., 0] * t.new_hw[1] / 1600 - t.crop_xy[0]
    v = src[..., 1] * t.new_hw[0] / 900 - t.crop_xy[1]
    front = depth > 0.1
    # the stored image is whole pixels of a 0.55 map: a crop lands within a source pixel of SparseBEV's
    torch.testing.assert_close(after[front], torch.stack([u, v], -1)[front], atol=1.0, rtol=0)


def test_training_refuses_shards_that_do_not_cover_the_augmentation():
    from sqs.train.detection_augment import require_cover

    require_cover((374, 880), PAPER_CFG, "here")
    with pytest.raises(ValueError, match=r"here: the shards hold 256 x 704 .* image_size = \[374, 880\]"):
        require_cover((256, 704), PAPER_CFG, "here")


def test_the_detection_pipeline_trains_on_covers_and_evaluates_on_test_time_crops():
    from pathlib import Path

    from sqs.pipeline.graph import load
    from sqs.train.detection_augment import covers

    graph = load(Path(__file__).resolve().parents[1] / "pipelines" / "nuscenes-detection.toml")
    checked = 0
    for node in graph.nodes.values():
        if node.kind not in ("finetune_detection", "evaluate_detection"):
            continue
        (ingest_id,) = [v for v in node.inputs.values() if graph.nodes[v].kind == "ingest"]
        stored = tuple(graph.nodes[ingest_id].params["image_size"])
        if node.kind == "finetune_detection":
            aug = DetectionAugmentConfig(**{k: tuple(v) if isinstance(v, list) else v
                                            for k, v in node.params["augment"].items()})  # fmt: skip
            assert aug.enabled and covers(stored, aug), (node.id, stored)
            export = [v for v in node.inputs.values() if graph.nodes[v].kind == "export"]
            for e in export:  # the queries of the test-time crop's export, found by token
                (pre_ingest,) = [v for v in graph.nodes[e].inputs.values() if graph.nodes[v].kind == "ingest"]
                assert tuple(graph.nodes[pre_ingest].params["image_size"]) == aug.final_hw
            checked += 1
        else:
            assert stored in ((256, 704), (512, 1408)), (node.id, stored)
    assert checked == 4


def _fake_export(root, shards: dict[str, list[str]]):
    """An export folder with one query store per shard: 2 Gaussians per sample, means[0, 0] = the sample's number."""
    import json

    import zarr

    (root / "queries").mkdir(parents=True)
    (root / "config.json").write_text(json.dumps({"pc_range": [-50, -50, -5, 50, 50, 3], "views": ["plain"],
                                                  "feature_dims": 4, "param_dims": 14}))  # fmt: skip
    number = 0
    for shard, tokens in shards.items():
        g = zarr.open_group(str(root / "queries" / shard), mode="w", zarr_format=3)
        n = len(tokens)
        arrays = {"count": np.full((n, 1), 2, np.int32), "means": np.zeros((n, 1, 2, 3), np.float32),
                  "scales": np.ones((n, 1, 2, 3), np.float16), "quats": np.tile(np.float16([1, 0, 0, 0]), (n, 1, 2, 1)),
                  "opacities": np.ones((n, 1, 2), np.float16), "colors": np.zeros((n, 1, 2, 3), np.float16),
                  "feats": np.zeros((n, 1, 2, 4), np.float16), "index": np.zeros((n, 1, 2), np.int32)}  # fmt: skip
        for row in range(n):
            arrays["means"][row, 0, 0, 0] = number
            number += 1
        for name, data in arrays.items():
            g.create_array(name, data=data)
        g.attrs["tokens"] = tokens


def test_a_training_ingest_apart_from_the_exports_finds_its_queries_by_token(tmp_path):
    """The cover ingest names its shards by its own content, the export by the test-time ingest's: a sample is
    read by (shard, row) where they agree, by token where they do not, and refused where no store holds it."""
    from sqs.model.exported_queries import ExportedQueries

    _fake_export(tmp_path, {"shard_00000_aaa.zarr": ["t0", "t1"], "shard_00001_aaa.zarr": ["t2", "t3"]})
    queries = ExportedQueries(tmp_path)
    assert queries.sample("shard_00001_aaa.zarr", 0, token="t2")["means"][0, 0] == 2  # aligned
    assert queries.sample("shard_00000_bbb.zarr", 1, token="t3")["means"][0, 0] == 3  # another ingest's name
    assert queries.sample("shard_00000_aaa.zarr", 0, token="t1")["means"][0, 0] == 1  # another ingest's order
    with pytest.raises(ValueError, match="no store holds t9: the export is of another dataset"):
        queries.sample("shard_00000_bbb.zarr", 0, token="t9")
