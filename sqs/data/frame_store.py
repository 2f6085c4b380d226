"""Per-scene frame store: every camera frame of a scene (keyframes and sweeps) stored once, in one zarr group.

Ingest with sweeps writes `frames/<scene>_<key>.zarr` per scene, and the scene's keyframe samples refer to
their camera frames by index (the shards' `frame_index`, sqs/data/shard.py), so SparseBEV's past frames, up
to ~56 camera frames (4.7 s) back, cost no copy per keyframe. Row f of the store is the f-th frame, in time
order, of every camera's own chain (nuScenes' cameras are not triggered together: each channel is its own
12 Hz `sample_data` chain); a camera with fewer frames leaves the last rows absent.

Arrays, F rows, N cameras (the order of the `cameras` attribute):
  `jpeg` uint8 (F,N,L) + `jpeg_length` int32 (F,N) + `jpeg_corner` int32 (F,N,2): each frame's JPEG as the
      shards store theirs (sqs/data/image_codec.py), length 0 = absent; or `images` uint8 (F,N,H,W,3) lossless;
  `present` bool (F,N): the frame's source could be read (an unreadable sweep is quarantined at ingest and the
      loader pads from the frames that exist, sqs/data/past_frames.py; an unreadable keyframe costs its sample,
      which the shard writer quarantines);
  `timestamps` int64 (F,N) microseconds; `intrinsics` float64 (F,N,3,3) after the resize/crop;
  `cam2global` float64 (F,N,4,4) OpenCV camera frame -> global, at the frame's own timestamp;
  `is_key_frame` bool (F,N).
Attributes: `scene`, `cameras`, `image_size`, `image_codec`, `format_version`, `files` (F x N source paths,
"" where no frame), `quarantine`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from sqs.data import image_codec, jpeg_array
from sqs.data.files import read_image
from sqs.data.geometry import invert
from sqs.data.images import ResizeCrop, decode_jpeg, jpeg_size, resize_crop
from sqs.data.sample import Camera, Sample
from sqs.data.shard import FORMAT_VERSION, write_shard

FRAMES_DIR = "frames"
FRAME_SKIPPED = "frame skipped, the loader pads from the frames that exist"


@dataclass(frozen=True)
class Frame:
    """One camera frame to store: `intrinsics` (3, 3) of the source file, `cam2global` (4, 4)."""

    channel: str
    path: str
    timestamp: int  # microseconds
    intrinsics: np.ndarray
    cam2global: np.ndarray
    width: int
    height: int
    sample: str  # the keyframe this frame is, or the keyframe it is a sweep of
    is_key_frame: bool


def scene_frames(samples: list[Sample], cameras: list[str]) -> dict[str, list[Frame]]:
    """channel -> the scene's frames of that camera in time order (keyframes and sweeps, each file once)."""
    chains: dict[str, dict[str, Frame]] = {c: {} for c in cameras}
    for s in samples:
        lidar2global = s.ego2global @ s.lidar2ego
        for cam, key in [(c, True) for c in s.cameras] + [(c, False) for c in s.sweeps]:
            if cam.channel in chains and cam.path not in chains[cam.channel]:
                chains[cam.channel][cam.path] = _frame(cam, lidar2global, s.token, key)
    return {c: sorted(f.values(), key=lambda fr: (fr.timestamp, fr.path)) for c, f in chains.items()}


def _frame(cam: Camera, lidar2global: np.ndarray, sample: str, key: bool) -> Frame:
    return Frame(cam.channel, cam.path, int(cam.timestamp), np.asarray(cam.intrinsics, dtype=np.float64),
                 lidar2global @ cam.cam2lidar, cam.width, cam.height, sample, key)


def keyframe_index(frames: dict[str, list[Frame]], sample: Sample) -> np.ndarray:
    """(N,) int32: the row of each of `sample`'s cameras in its scene's store."""
    rows = {c: {f.path: i for i, f in enumerate(fs)} for c, fs in frames.items()}
    return np.array([rows[cam.channel][cam.path] for cam in sample.cameras], dtype=np.int32)


def write_frame_store(path: str | Path, scene: str, frames: dict[str, list[Frame]], image_size: tuple[int, int],
                      codec: image_codec.ImageCodec) -> list[dict]:
    """Decode, resize/crop and encode every frame into the store at `path`; returns the quarantine records of the
    frames that could not be read (kept absent)."""
    cameras = list(frames)
    rows = max((len(f) for f in frames.values()), default=0)
    out_h, out_w = image_size
    encoded = [[None] * len(cameras) for _ in range(rows)]
    pixels = np.zeros((rows, len(cameras), out_h, out_w, 3), dtype=np.uint8) if codec.kind != image_codec.JPEG \
        else None
    corner = np.zeros((rows, len(cameras), 2), dtype=np.int32)
    present = np.zeros((rows, len(cameras)), dtype=bool)
    key = np.zeros((rows, len(cameras)), dtype=bool)
    stamps = np.zeros((rows, len(cameras)), dtype=np.int64)
    Ks = np.tile(np.eye(3), (rows, len(cameras), 1, 1))
    poses = np.tile(np.eye(4), (rows, len(cameras), 1, 1))
    files = [[""] * len(cameras) for _ in range(rows)]
    quarantine = []
    for n, channel in enumerate(cameras):
        for f, fr in enumerate(frames[channel]):
            files[f][n], stamps[f, n], poses[f, n], key[f, n] = fr.path, fr.timestamp, fr.cam2global, fr.is_key_frame
            try:
                data = read_image(fr.path)
                full_h, full_w = jpeg_size(data, (fr.height, fr.width) if fr.width and fr.height else None)
                rc = ResizeCrop.fit(full_h, full_w, out_h, out_w)
                image, _, _ = decode_jpeg(data, rc.scale)
                image = resize_crop(image, full_h, full_w, rc)
            except Exception as e:  # noqa: BLE001 - whatever a missing or damaged file provokes
                if fr.is_key_frame:
                    continue  # its sample is quarantined by the shard writer, which decodes it too
                reason = "file not found" if isinstance(e, FileNotFoundError) else str(e) or type(e).__name__
                quarantine.append({"sample": fr.sample, "file": fr.path,
                                   "field": f"{channel}.{'image' if fr.is_key_frame else 'sweep'}",
                                   "reason": reason, "action": FRAME_SKIPPED})
                continue
            present[f, n], Ks[f, n] = True, rc.intrinsics(fr.intrinsics)
            if pixels is None:
                encoded[f][n], corner[f, n] = image_codec.encode(data, image, rc, codec)
            else:
                pixels[f, n] = image
    arrays = {"present": present, "timestamps": stamps, "intrinsics": Ks, "cam2global": poses, "is_key_frame": key}
    if pixels is None:
        arrays["jpeg"], arrays["jpeg_length"] = jpeg_array.pack(encoded)
        arrays["jpeg_corner"] = corner
    else:
        arrays["images"] = pixels
    attrs = {"scene": scene, "cameras": cameras, "image_size": [out_h, out_w], "image_codec": codec.to_dict(),
             "format_version": FORMAT_VERSION, "files": files, "quarantine": quarantine}
    write_shard(path, arrays, attrs)
    return quarantine


class FrameStore:
    """One scene's store, read-only; the small arrays (poses, timestamps, presence) are read once, at open."""

    def __init__(self, path: str | Path):
        self.path = str(path)
        self.group = zarr.open_group(self.path, mode="r")
        self.cameras = list(self.group.attrs["cameras"])
        self.image_size = tuple(self.group.attrs["image_size"])
        self.present = self.group["present"][...]
        self.timestamps = self.group["timestamps"][...]
        self.intrinsics = self.group["intrinsics"][...]
        self.cam2global = self.group["cam2global"][...]
        self._jpeg = "jpeg" in self.group
        if self._jpeg:
            self.lengths, self.corners = self.group["jpeg_length"][...], self.group["jpeg_corner"][...]

    def __len__(self) -> int:
        return self.present.shape[0]

    def images(self, rows: np.ndarray, min_scale: float = 1.0) -> np.ndarray:
        """(N,h,w,3) uint8 RGB: camera n's frame at row rows[n] (each row read once, whatever the cameras share).

        ValueError naming the store, the row and the camera when a frame is absent.
        """
        cache: dict[int, np.ndarray] = {}
        out = []
        for n, f in enumerate(int(r) for r in rows):
            if not self.present[f, n]:
                raise ValueError(f"{self.path}: frame {f} of {self.cameras[n]} is absent (quarantined at ingest)")
            if f not in cache:
                cache[f] = self.group["jpeg" if self._jpeg else "images"][f]
            if not self._jpeg:
                out.append(cache[f][n])
                continue
            data = cache[f][n, :int(self.lengths[f, n])].tobytes()
            out.append(image_codec.decode(data, self.corners[f, n], self.image_size, min_scale))
        return np.stack(out)

    def cam2lidar(self, rows: np.ndarray, lidar2global: np.ndarray) -> np.ndarray:
        """(N, 4, 4): camera n's frame at rows[n] in the LiDAR frame whose pose is `lidar2global` (ego motion in)."""
        return invert(lidar2global) @ self.cam2global[np.asarray(rows), np.arange(len(rows))]
