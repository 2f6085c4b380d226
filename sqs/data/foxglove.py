"""Foxglove protobuf messages built from arrays, and the topic layout of foxglove's nuScenes converter.

The MCAP converter (`mcap_convert`), reader (`mcap_reader`) and exporter (`mcap_export`) share these. Every
builder takes numpy arrays in sqs's conventions (metres, radians, quaternions w, x, y, z, timestamps in integer
nanoseconds) and returns one `foxglove_schemas_protobuf` message; Foxglove itself orders quaternions x, y, z, w,
which only `_set_quaternion` deals with. A FrameTransform gives the pose of the child frame in the parent frame
(p_parent = R p_child + t), the same meaning as a 4x4 `child2parent` matrix here.
"""

from __future__ import annotations

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from sqs.data.geometry import matrix_to_quat
from sqs.data.surroundocc import POINT_CLOUD_RANGE, VOXEL_SIZE
from sqs.data.sample import DETECTION_CLASSES

# --- the converter's layout (foxglove/nuscenes2mcap after its "lowercase" commit) -------------------------------

TF_TOPIC = "/tf"
LIDAR_TOPIC = "/lidar_top"
ANNOTATIONS_TOPIC = "/markers/annotations"
MAP_FRAME = "map"  # the nuScenes global frame
EGO_FRAME = "base_link"  # the ego vehicle
SCENE_INFO = "scene-info"  # metadata: description, name, location, vehicle, date_captured
# sqs's own metadata record: {LiDAR timestamp (microseconds, decimal): sample token} for every keyframe, written
# before any message so that a truncated file still says which keyframes it should have held.
KEYFRAMES = "sqs-keyframes"


def image_topic(channel: str) -> str:
    """`CAM_FRONT` -> `/cam_front/image_rect_compressed`."""
    return f"/{channel.lower()}/image_rect_compressed"


def calibration_topic(channel: str) -> str:
    return f"/{channel.lower()}/camera_info"


# --- colours --------------------------------------------------------------------------------------------------

# RGB in [0, 1] per detection class (in DETECTION_CLASSES order); boxes of no detection class are grey.
BOX_COLOURS = np.array([
    [1.00, 0.62, 0.00], [1.00, 0.39, 0.28], [0.91, 0.59, 0.48], [1.00, 0.27, 0.00], [0.91, 0.59, 0.07],
    [0.86, 0.08, 0.24], [1.00, 0.24, 0.39], [0.00, 0.00, 0.90], [0.18, 0.31, 0.31], [0.44, 0.50, 0.56],
])
OTHER_BOX_COLOUR = np.array([0.6, 0.6, 0.6])

# RGB in [0, 1] per SurroundOcc label 0..16 (sqs.data.surroundocc.CLASSES); 0 (empty) is never drawn.
OCCUPANCY_COLOURS = np.array([
    [0, 0, 0], [255, 120, 50], [255, 192, 203], [255, 255, 0], [0, 150, 245], [0, 255, 255], [200, 180, 0],
    [255, 0, 0], [255, 240, 150], [135, 60, 0], [160, 32, 240], [255, 0, 255], [139, 137, 137], [75, 0, 75],
    [150, 240, 80], [230, 230, 250], [0, 175, 0],
]) / 255.0


def box_colour(label: str) -> np.ndarray:
    """(3,) RGB in [0, 1] of a detection class name ("" or unknown: grey)."""
    return BOX_COLOURS[DETECTION_CLASSES.index(label)] if label in DETECTION_CLASSES else OTHER_BOX_COLOUR


# --- transforms -----------------------------------------------------------------------------------------------

def _set_quaternion(field, wxyz) -> None:
    w, x, y, z = (float(v) for v in wxyz)
    field.x, field.y, field.z, field.w = x, y, z, w


def _set_pose(pose, translation, wxyz) -> None:
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in translation)
    _set_quaternion(pose.orientation, wxyz)


def yaw_quaternion(yaw: float) -> np.ndarray:
    """(4,) w, x, y, z of a rotation by `yaw` radians about z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def frame_transform(parent: str, child: str, t_ns: int, translation, rotation_wxyz) -> FrameTransform:
    """The pose of `child` in `parent` at `t_ns`: translation (3,) metres, rotation (4,) w, x, y, z."""
    msg = FrameTransform(parent_frame_id=parent, child_frame_id=child)
    msg.timestamp.FromNanoseconds(int(t_ns))
    msg.translation.x, msg.translation.y, msg.translation.z = (float(v) for v in translation)
    _set_quaternion(msg.rotation, rotation_wxyz)
    return msg


def matrix_transform(parent: str, child: str, t_ns: int, child2parent: np.ndarray) -> FrameTransform:
    """`frame_transform` from a rigid (4, 4) matrix mapping child-frame points into the parent frame."""
    return frame_transform(parent, child, t_ns, child2parent[:3, 3], matrix_to_quat(child2parent[:3, :3]))


# --- images ---------------------------------------------------------------------------------------------------

def compressed_image(data: bytes, fmt: str, frame: str, t_ns: int) -> CompressedImage:
    """An already encoded image (`fmt` "jpeg" or "png") seen by camera `frame`."""
    msg = CompressedImage(frame_id=frame, data=bytes(data), format=fmt)
    msg.timestamp.FromNanoseconds(int(t_ns))
    return msg


def _to_uint8(rgb: np.ndarray) -> np.ndarray:
    """uint8 as is; floats are taken as [0, 1] (a renderer's output) and rounded."""
    if rgb.dtype == np.uint8:
        return rgb
    return np.round(np.clip(np.asarray(rgb, dtype=np.float32), 0.0, 1.0) * 255).astype(np.uint8)


def jpeg_image(rgb: np.ndarray, frame: str, t_ns: int, quality: int = 90) -> CompressedImage:
    """(H, W, 3) RGB, uint8 or float in [0, 1], as a JPEG CompressedImage."""
    bgr = cv2.cvtColor(np.ascontiguousarray(_to_uint8(rgb)), cv2.COLOR_RGB2BGR)
    ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"OpenCV could not encode a {rgb.shape} image as JPEG")
    return compressed_image(data.tobytes(), "jpeg", frame, t_ns)


def depth_colours(depth: np.ndarray, max_depth: float) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 RGB: turbo from blue (near) to red (`max_depth` and beyond), black where 0."""
    depth = np.asarray(depth, dtype=np.float32)
    level = np.round(np.clip(depth / max_depth, 0.0, 1.0) * 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(level, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[~(depth > 0)] = 0  # no return (or nan): black, so sparse LiDAR depth reads as dots
    return rgb


def depth_image(depth: np.ndarray, frame: str, t_ns: int, max_depth: float = 50.0) -> CompressedImage:
    """(H, W) depth in metres (0 = none), colour-mapped by `depth_colours`, as a lossless PNG CompressedImage."""
    bgr = cv2.cvtColor(depth_colours(depth, max_depth), cv2.COLOR_RGB2BGR)
    ok, data = cv2.imencode(".png", bgr)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {depth.shape} depth image as PNG")
    return compressed_image(data.tobytes(), "png", frame, t_ns)


def camera_calibration(K: np.ndarray, width: int, height: int, frame: str, t_ns: int) -> CameraCalibration:
    """A pinhole camera without distortion: K (3, 3) pixels, R = I, P = [K | 0], as the converter writes it."""
    K = np.asarray(K, dtype=np.float64)
    msg = CameraCalibration(frame_id=frame, width=int(width), height=int(height))
    msg.timestamp.FromNanoseconds(int(t_ns))
    msg.K[:] = K.reshape(-1).tolist()
    msg.R[:] = np.eye(3).reshape(-1).tolist()
    msg.P[:] = np.hstack([K, np.zeros((3, 1))]).reshape(-1).tolist()
    return msg


# --- point clouds ---------------------------------------------------------------------------------------------

NUMERIC_TYPES = {  # numpy dtype -> PackedElementField.NumericType
    np.dtype(np.uint8): PackedElementField.UINT8, np.dtype(np.int8): PackedElementField.INT8,
    np.dtype("<u2"): PackedElementField.UINT16, np.dtype("<i2"): PackedElementField.INT16,
    np.dtype("<u4"): PackedElementField.UINT32, np.dtype("<i4"): PackedElementField.INT32,
    np.dtype("<f4"): PackedElementField.FLOAT32, np.dtype("<f8"): PackedElementField.FLOAT64,
}

# A nuScenes `.pcd.bin` point: five little-endian float32.
LIDAR_POINT = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<f4")])


def point_cloud(points: np.ndarray, frame: str, t_ns: int) -> PointCloud:
    """A structured array (N,) of points (its field names, offsets and types become the cloud's fields)."""
    points = np.ascontiguousarray(points)
    msg = PointCloud(frame_id=frame, point_stride=points.dtype.itemsize, data=points.tobytes())
    msg.timestamp.FromNanoseconds(int(t_ns))
    _set_pose(msg.pose, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    for name in points.dtype.names:
        dtype, offset = points.dtype.fields[name][:2]
        msg.fields.add(name=name, offset=offset, type=NUMERIC_TYPES[dtype])
    return msg


def gaussians_cloud(means: np.ndarray, colors: np.ndarray, opacities: np.ndarray | None, frame: str,
                    t_ns: int) -> PointCloud:
    """Gaussians as coloured points: means (G, 3) metres, colors (G, 3) RGB in [0, 1], opacities (G,) in [0, 1].

    Fields x, y, z (float32) and red, green, blue, alpha (uint8), which Foxglove colours by as "RGBA (separate
    fields)".
    """
    G = len(means)
    points = np.zeros(G, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")])
    for i, axis in enumerate("xyz"):
        points[axis] = means[:, i]
    rgb = _to_uint8(np.asarray(colors, dtype=np.float32))
    for i, channel in enumerate(("red", "green", "blue")):
        points[channel] = rgb[:, i]
    points["alpha"] = _to_uint8(np.ones(G) if opacities is None else np.asarray(opacities, dtype=np.float32))
    return point_cloud(points, frame, t_ns)


# --- scene entities -------------------------------------------------------------------------------------------

def _colour(rgb, alpha: float) -> Color:
    r, g, b = (float(v) for v in rgb)
    return Color(r=r, g=g, b=b, a=float(alpha))


def scene_update(entities: list[SceneEntity], t_ns: int) -> SceneUpdate:
    """Replace everything a topic showed with `entities`: a delete-all first, so boxes of the previous frame that
    are gone now vanish instead of lingering (Foxglove applies deletions before the entities of an update)."""
    msg = SceneUpdate()
    deletion = msg.deletions.add(type=SceneEntityDeletion.ALL)
    deletion.timestamp.FromNanoseconds(int(t_ns))
    msg.entities.extend(entities)
    return msg


def _entity(entity_id: str, frame: str, t_ns: int, metadata: dict[str, str] | None = None) -> SceneEntity:
    entity = SceneEntity(id=entity_id, frame_id=frame, frame_locked=True)
    entity.timestamp.FromNanoseconds(int(t_ns))
    for key, value in (metadata or {}).items():
        entity.metadata.append(KeyValuePair(key=key, value=str(value)))
    return entity


def box_entity(entity_id: str, frame: str, t_ns: int, center, size_wlh, rotation_wxyz, rgb,
               metadata: dict[str, str] | None = None, alpha: float = 0.5) -> SceneEntity:
    """One 3D box: centre (3,) metres and rotation (4,) w, x, y, z in `frame`, size as nuScenes orders it (width,
    length, height) with the length along the box's x axis, the way Foxglove's cube sizes are read."""
    entity = _entity(entity_id, frame, t_ns, metadata)
    cube = entity.cubes.add()
    _set_pose(cube.pose, center, rotation_wxyz)
    w, l, h = (float(v) for v in size_wlh)
    cube.size.x, cube.size.y, cube.size.z = l, w, h
    cube.color.CopyFrom(_colour(rgb, alpha))
    return entity


def boxes_update(centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray, labels: list[str], frame: str,
                 t_ns: int, scores: np.ndarray | None = None, ids: list[str] | None = None) -> SceneUpdate:
    """K boxes as one SceneUpdate (one entity each): centers (K, 3) metres, sizes (K, 3) w/l/h, yaws (K,) radians
    about z of `frame`, labels (K,) detection class names; `scores` (K,) for detections (kept as metadata, and
    as the cube's opacity); `ids` default to the box's index."""
    entities = []
    for k in range(len(centers)):
        metadata = {"label": labels[k]}
        alpha = 0.5
        if scores is not None:
            metadata["score"] = f"{float(scores[k]):.4f}"
            alpha = 0.2 + 0.6 * float(np.clip(scores[k], 0.0, 1.0))
        entity_id = ids[k] if ids is not None else str(k)
        entities.append(box_entity(entity_id, frame, t_ns, centers[k], sizes[k], yaw_quaternion(float(yaws[k])),
                                   box_colour(labels[k]), metadata, alpha))
    return scene_update(entities, t_ns)


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        out.append((n & 0x7F) | (0x80 if n > 0x7F else 0))
        n >>= 7
        if not n:
            return bytes(out)


def _layout(descriptor) -> tuple[bytes, list[int]]:
    """The wire bytes of a message whose every leaf is a double, all written (zeros too) in field order, and the
    offsets of those doubles: a fixed layout, so many such messages can be filled in at once with numpy."""
    body, offsets = b"", []
    for f in descriptor.fields:
        if f.type == f.TYPE_DOUBLE:
            body += bytes([f.number << 3 | 1])  # wire type 1: 64-bit
            offsets.append(len(body))
            body += bytes(8)
        else:
            sub, sub_offsets = _layout(f.message_type)
            head = bytes([f.number << 3 | 2]) + _varint(len(sub))  # wire type 2: length-delimited
            offsets += [len(body) + len(head) + o for o in sub_offsets]
            body += head + sub
    return body, offsets


def _add_primitives(entity: SceneEntity, kind: str, centres, rotations_wxyz, sizes, rgba) -> None:
    """Append M cubes or spheres (`kind` "cubes" or "spheres") to `entity`: centres (M, 3), rotations (M, 4)
    w, x, y, z, sizes (M, 3) metres, rgba (M, 4) in [0, 1].

    Building 100k primitives one protobuf object at a time takes seconds, and an occupancy grid or a Gaussian
    set has that many, so their wire bytes are filled in with numpy and parsed once.
    """
    field = SceneEntity.DESCRIPTOR.fields_by_name[kind]
    body, offsets = _layout(field.message_type)  # pose (position x,y,z; orientation x,y,z,w), size x,y,z, color
    head = bytes([field.number << 3 | 2]) + _varint(len(body))
    q = np.asarray(rotations_wxyz, dtype=np.float64).reshape(-1, 4)
    columns = np.hstack([np.asarray(centres, dtype=np.float64).reshape(-1, 3), q[:, 1:], q[:, :1],
                         np.asarray(sizes, dtype=np.float64).reshape(-1, 3),
                         np.asarray(rgba, dtype=np.float64).reshape(-1, 4)])
    assert columns.shape[1] == len(offsets), (kind, len(offsets))
    records = np.tile(np.frombuffer(head + body, dtype=np.uint8), (len(columns), 1))
    for k, offset in enumerate(offsets):
        at = len(head) + offset
        records[:, at:at + 8] = columns[:, k:k + 1].astype("<f8").view(np.uint8)
    entity.MergeFromString(records.tobytes())


def occupancy_entity(labels: np.ndarray, frame: str, t_ns: int, voxel_size: float = VOXEL_SIZE,
                     origin=POINT_CLOUD_RANGE[:3], entity_id: str = "occupancy", alpha: float = 0.9) -> SceneEntity:
    """Occupied voxels as cubes: labels (X, Y, Z) uint8 in SurroundOcc's convention (0 empty and 255 ignore are
    not drawn); voxel (i, j, k) spans origin + voxel_size * [i, i+1) x [j, j+1) x [k, k+1) metres in `frame`."""
    labels = np.asarray(labels)
    occupied = np.argwhere((labels > 0) & (labels < len(OCCUPANCY_COLOURS)))
    entity = _entity(entity_id, frame, t_ns, {"voxels": str(len(occupied))})
    M = len(occupied)
    rgba = np.hstack([OCCUPANCY_COLOURS[labels[tuple(occupied.T)]], np.full((M, 1), alpha)])
    _add_primitives(entity, "cubes", np.asarray(origin, dtype=np.float64) + voxel_size * (occupied + 0.5),
                    np.tile([1.0, 0.0, 0.0, 0.0], (M, 1)), np.full((M, 3), float(voxel_size)), rgba)
    return entity


def gaussians_entity(means: np.ndarray, scales: np.ndarray, quats: np.ndarray, colors: np.ndarray,
                     opacities: np.ndarray | None = None, frame: str = "lidar_top", t_ns: int = 0,
                     sigmas: float = 1.0, entity_id: str = "gaussians") -> SceneEntity:
    """3D Gaussians as ellipsoids: means (G, 3) metres, scales (G, 3) standard deviations in metres along the
    Gaussian's own axes, quats (G, 4) w, x, y, z (any norm), colors (G, 3) RGB in [0, 1], opacities (G,) in
    [0, 1] (the ellipsoid's alpha; default 1). Each ellipsoid's semi-axes are `sigmas` standard deviations."""
    G = len(means)
    quats = np.asarray(quats, dtype=np.float64).reshape(-1, 4)
    opacities = np.ones(G) if opacities is None else np.asarray(opacities, dtype=np.float64).reshape(-1)
    rgba = np.clip(np.hstack([np.asarray(colors, dtype=np.float64).reshape(-1, 3), opacities[:, None]]), 0.0, 1.0)
    entity = _entity(entity_id, frame, t_ns, {"gaussians": str(G)})
    _add_primitives(entity, "spheres", means, quats / np.linalg.norm(quats, axis=1, keepdims=True),
                    2.0 * sigmas * np.asarray(scales, dtype=np.float64), rgba)
    return entity
