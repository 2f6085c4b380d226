"""SparseBEV's temporal sampling: points warped back along the box's velocity into each past frame, projected with
that frame's camera, and the velocity regressed over the frame gap."""

import dataclasses

import pytest
import torch

from sqs.model.box_coder import encode_boxes
from sqs.model.detector import SparseBEVDetector
from sqs.model.detector_config import PRESETS
from sqs.model.deformable import lidar_to_image
from sqs.model.sparsebev import AdaptiveSampling, SparseBEVLayer

H, W, F_PX = 48, 64, 50.0
EGO_SPEED = 5.0  # m/s along the LiDAR's +x
KEY_POSITION, VELOCITY = (20.0, 0.0, 0.0), (0.0, 4.0)  # the object at the keyframe, and its true velocity (m/s)
AGES = (0.0, 0.5, 1.0)  # seconds before the keyframe, per frame


def forward_camera(age: float):
    """One pinhole camera looking along +x, at the place the ego was `age` seconds before the keyframe, in the
    keyframe's LiDAR frame: (intrinsics (3, 3), cam2lidar (4, 4))."""
    K = torch.tensor([[F_PX, 0, W / 2], [0, F_PX, H / 2], [0, 0, 1.0]])
    cam2lidar = torch.eye(4)
    cam2lidar[:3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # camera x right, y down, z forward
    cam2lidar[0, 3] = -EGO_SPEED * age
    return K, cam2lidar


def object_images():
    """Per frame, a one-channel feature map that is a Gaussian blob (σ 1.5 px) where the moving object appears in
    that frame: (1, T, 1, H, W), and each frame's lidar2img (1, T, 3, 4)."""
    maps, projections = [], []
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    for age in AGES:
        K, cam2lidar = forward_camera(age)
        lidar2img = lidar_to_image(K[None, None], cam2lidar[None, None])[0, 0]
        x, y, z = KEY_POSITION[0] - VELOCITY[0] * age, KEY_POSITION[1] - VELOCITY[1] * age, KEY_POSITION[2]
        pix = lidar2img @ torch.tensor([x, y, z, 1.0])
        pu, pv = pix[0] / pix[2], pix[1] / pix[2]
        maps.append(torch.exp(-((u - pu) ** 2 + (v - pv) ** 2) / (2 * 1.5**2)))
        projections.append(lidar2img)
    return torch.stack(maps)[None, :, None], torch.stack(projections)[None]


def sampled_at_object(velocity) -> torch.Tensor:
    """What a box at the keyframe position with `velocity` samples at its centre in each frame: (T,)."""
    sampling = AdaptiveSampling(embed_dims=4, strides=(1,), num_groups=1, num_points=1)
    torch.nn.init.zeros_(sampling.sampling_offset.bias)  # the one point at the box centre
    fmap, lidar2img = object_images()
    box = encode_boxes(torch.tensor([[KEY_POSITION]]), torch.ones(1, 1, 3), torch.zeros(1, 1),
                       torch.tensor([[velocity]]))  # fmt: skip
    time_diff = torch.tensor([AGES])
    out = sampling(torch.zeros(1, 1, 4), box, [fmap.expand(1, len(AGES), 4, H, W)], lidar2img, (H, W), time_diff)
    assert out.shape == (1, 1, 1, len(AGES), 4)  # (B, Q, G, T P, D / G), every channel the same map
    return out[0, 0, 0, :, 0]


def test_points_follow_the_object_when_the_velocity_is_right():
    right = sampled_at_object(VELOCITY)
    # On the blob's peak in every frame, ego motion included (a bilinear read of a blob sampled at pixel centres
    # peaks at 0.89 when the peak falls on a pixel corner, as the keyframe's does).
    assert torch.all(right > 0.85), right
    still = sampled_at_object((0.0, 0.0))
    assert still[0] > 0.85 and torch.all(still[1:] < 0.05), still  # the keyframe only: no warp there
    wrong = sampled_at_object((0.0, -4.0))
    assert torch.all(wrong[1:] < 1e-3), wrong  # the wrong way drifts further off with every frame


def test_frames_are_checked_and_velocity_is_a_displacement_over_the_frame_gap():
    torch.manual_seed(0)
    layer = SparseBEVLayer(embed_dims=16, strides=(1,), pc_range=(-40, -40, -5, 40, 40, 3), num_heads=2,
                           num_groups=2, num_points=2, mixing_out_points=4, ffn_dims=16, num_frames=3).eval()
    fmap, lidar2img = object_images()
    feats = [fmap.expand(1, 3, 16, H, W).contiguous()]
    queries, box = torch.randn(1, 5, 16), torch.rand(1, 5, 10)
    for gaps, divisor in (((0.0, 0.5, 1.0), 0.5), ((0.0, 0.0, 0.0), 1.0)):  # a padded sweep has no gap: 1 s
        out, _, refined = layer(queries, box, feats, lidar2img, (H, W), time_diff=torch.tensor([gaps]))
        raw = layer.reg_branch(out)[..., 8:10]
        torch.testing.assert_close(refined[..., 8:10], raw / divisor)
        torch.testing.assert_close(refined[..., 3:8], layer.reg_branch(out)[..., 3:8])
    with pytest.raises(ValueError, match="built for 3 frame"):
        layer(queries, box, feats, lidar2img, (H, W))


def test_a_multi_frame_detector_trains_through_every_frame():
    cfg = dataclasses.replace(PRESETS["tiny"], num_frames=2, denoising_groups=0)
    torch.manual_seed(0)
    model = SparseBEVDetector(cfg)
    K, cam2lidar = zip(*(forward_camera(age) for age in (0.0, 0.5)))
    images = torch.rand(1, 2, 64, 96, 3, requires_grad=True)  # frame 0's camera, then frame 1's
    out = model(images, torch.stack(K)[None], torch.stack(cam2lidar)[None], time_diff=torch.tensor([[0.0, 0.5]]))
    out.logits.sum().backward()
    assert images.grad[0, 0].abs().sum() > 0 and images.grad[0, 1].abs().sum() > 0  # the past frame is read too
    with pytest.raises(ValueError, match="reads 2 frame"):
        model(images.detach(), torch.stack(K)[None], torch.stack(cam2lidar)[None])


def test_the_detection_head_reads_past_frames_trains_and_predicts(ray_session, tmp_path):
    """Synthetic scenes with 12 Hz camera sweeps, ingested into frame stores: the 3-frame tiny detector reads the
    keyframe and two past frames (SparseBEV's rule) with their ages, trains with the augmentations, and predicts."""
    from sqs.data.dataset import ShardDataset
    from sqs.data.ingest import ingest
    from sqs.data.synthetic import write_dataset
    from sqs.infer.predict_detection import predict
    from sqs.train.finetune_detection import DETECTION, DetectionSamples
    from sqs.train.finetune_detection_config import DetectionAugmentConfig, DetectionFinetuneConfig
    from sqs.train.loop import train

    write_dataset(tmp_path / "src", scenes=1, samples_per_scene=3, seed=2, image_size=(72, 128), sweeps=True)
    # 61 rows: the cover of the resize draws below (sqs/train/detection_augment.py cover_hw)
    ingest(tmp_path / "src", "nuscenes", tmp_path / "data", image_size=(61, 128), sweeps=True, progress=False)
    augment = DetectionAugmentConfig(enabled=True, source_hw=(72, 128), final_hw=(48, 128), resize=(0.9, 1.1))
    cfg = DetectionFinetuneConfig(preset="tiny", steps=2, checkpoint_every=2, split="", precision="fp16",
                                  model=dict(num_frames=3, image_size=(48, 128)), augment=augment)  # fmt: skip
    dataset = ShardDataset(tmp_path / "data", **DETECTION.dataset_options(cfg))
    samples = DetectionSamples(dataset, [0, 1, 2], (-40, -40, -5, 40, 40, 3), augment=cfg.augment)
    batch = samples.collate([samples[2]])
    assert batch["images"].shape == (1, 3 * 6, 48, 128, 3) and batch["time_diff"].shape == (1, 3)
    ages = batch["time_diff"][0]
    # the keyframe, then one interval of 4 to 8 camera frames (12 Hz) back, then two intervals
    assert ages[0] == 0 and 4 / 12 - 0.01 < ages[1] < 8 / 12 + 0.01 and abs(ages[2] - 2 * ages[1]) < 0.01, ages
    from sqs.train.photometric_config import PhotometricConfig

    coloured = DetectionSamples(dataset, [0, 1, 2], (-40, -40, -5, 40, 40, 3), augment=cfg.augment,
                                photometric=PhotometricConfig(enabled=True, prob=1.0))[2]["images"]
    plain = samples[2]["images"].float() / 255
    assert coloured.dtype == torch.float32 and coloured.shape == plain.shape
    # every image of every frame has its own draw: the per-image mean shifts differ
    shifts = (coloured - plain).flatten(1).mean(1)
    assert len({round(float(x), 4) for x in shifts}) == len(shifts)
    summary = train(DETECTION, cfg, tmp_path / "data", log_dir=tmp_path / "log")
    assert summary["step"] == 2 and torch.isfinite(torch.tensor(summary["loss"]))
    model = DETECTION.model_from_config(json_config(DETECTION.model_config(cfg, None)))
    results = predict(model, tmp_path / "data")
    assert len(results) == 3


def json_config(cfg) -> dict:
    import json

    return json.loads(json.dumps(dataclasses.asdict(cfg)))
