"""rosbag2 writing and reading with `rosbags`, no rclpy (DESIGN §5, bags).

Bags carry the topics a RealSense driver publishes (sensor_msgs/Image rgb8 colour, depth
aligned to colour as 16UC1 millimetres or 32FC1 metres, sensor_msgs/CameraInfo) plus
geometry_msgs/PoseStamped ground truth, so a recorded camera bag reads the same way.
Messages are built from a rosbags typestore and written with `serialize_cdr`, as evo does;
bag log times are the header stamps in integer nanoseconds.
"""
from __future__ import annotations

import shutil
import struct
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mmdslam_ros.camera import Camera
from mmdslam_ros.datasets.errors import DatasetError
from mmdslam_ros.datasets.images import check_camera, decode_image, encode_image
from mmdslam_ros.datasets.sequence import FrameSequence, readable_frames, sequence_name
from mmdslam_ros.datasets.tum import associate, interpolate_poses
from mmdslam_ros.geometry import quat_to_rotation, rotation_to_quat
from mmdslam_ros.progress import is_terminal
from mmdslam_ros.undistortion import undistorter_for

FRAME_ID = 'camera_color_optical_frame'
MAP_FRAME = 'map'
IMAGE_TYPE = 'sensor_msgs/msg/Image'
CAMERA_INFO_TYPE = 'sensor_msgs/msg/CameraInfo'
POSE_TYPE = 'geometry_msgs/msg/PoseStamped'
STORAGES = ('mcap', 'sqlite3')
DEPTH_ENCODINGS = ('16UC1', '32FC1')


@dataclass(frozen=True)
class TopicNames:
    """Topic names of a bag; the defaults are realsense-ros's with namespace `camera`."""

    color: str = '/camera/color/image_raw'  # sensor_msgs/Image, rgb8 (bgr8, mono8 read too)
    depth: str = '/camera/aligned_depth_to_color/image_raw'  # 16UC1 mm or 32FC1 m
    camera_info: str = '/camera/color/camera_info'  # sensor_msgs/CameraInfo of the colour
    groundtruth: str = '/groundtruth/pose'  # geometry_msgs/PoseStamped T_wc, frame 'map'


@dataclass(frozen=True)
class WriteStats:
    """What `write_bag` wrote."""

    frames: int
    bytes: int
    seconds: float


def typestore():
    """Return the rosbags typestore of ROS 2 Jazzy (Humble on an older rosbags)."""
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(getattr(Stores, 'ROS2_JAZZY', Stores.ROS2_HUMBLE))


def stamp_to_ns(stamp: float) -> int:
    """Convert float seconds to integer nanoseconds (rounded, not truncated)."""
    return int(round(float(stamp) * 1e9))


class _MessageFactory:
    """Build the typestore messages of one frame."""

    def __init__(self, store):
        self.store = store
        t = store.types
        self.Time, self.Header = t['builtin_interfaces/msg/Time'], t['std_msgs/msg/Header']
        self.Image, self.CameraInfo = t[IMAGE_TYPE], t[CAMERA_INFO_TYPE]
        self.ROI = t['sensor_msgs/msg/RegionOfInterest']
        self.PoseStamped, self.Pose = t[POSE_TYPE], t['geometry_msgs/msg/Pose']
        self.Point = t['geometry_msgs/msg/Point']
        self.Quaternion = t['geometry_msgs/msg/Quaternion']

    def header(self, ns: int, frame_id: str):
        return self.Header(stamp=self.Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000),
                           frame_id=frame_id)

    def image(self, ns: int, array: np.ndarray, encoding: str):
        step, data = encode_image(array, encoding)
        return self.Image(header=self.header(ns, FRAME_ID), height=array.shape[0],
                          width=array.shape[1], encoding=encoding, is_bigendian=0, step=step,
                          data=np.frombuffer(data, dtype=np.uint8))

    def camera_info(self, ns: int, cam: Camera):
        K = cam.K
        P = np.zeros((3, 4))
        P[:, :3] = K
        roi = self.ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return self.CameraInfo(header=self.header(ns, FRAME_ID), height=cam.height,
                               width=cam.width, distortion_model='plumb_bob', d=np.zeros(5),
                               k=K.reshape(-1), r=np.eye(3).reshape(-1), p=P.reshape(-1),
                               binning_x=0, binning_y=0, roi=roi)

    def pose(self, ns: int, T: np.ndarray):
        q = rotation_to_quat(T[:3, :3])
        pose = self.Pose(position=self.Point(x=float(T[0, 3]), y=float(T[1, 3]),
                                             z=float(T[2, 3])),
                         orientation=self.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))
        return self.PoseStamped(header=self.header(ns, MAP_FRAME), pose=pose)


def write_bag(seq, out_path: str | Path, storage: str = 'mcap', depth_encoding: str = '16UC1',
              topics: TopicNames = TopicNames(), progress: bool = True,
              max_frames: int | None = None, overwrite: bool = False) -> WriteStats:
    """Write a sequence to a rosbag2 bag (a folder with metadata.yaml and one storage file).

    Args:
        seq: any sequence of the protocol (len, [i] -> RGBDFrame, .camera).
        out_path: the bag folder to create.
        storage: 'mcap' or 'sqlite3'.
        depth_encoding: '16UC1' (millimetres, rounded) or '32FC1' (metres, exact).
        topics: topic names.
        progress: show a tqdm bar.
        max_frames: write at most this many frames.
        overwrite: replace an existing bag folder.

    Returns:
        frames written, bytes on disk and wall time.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    if storage not in STORAGES:
        raise ValueError(f'unknown storage {storage!r}; use one of {", ".join(STORAGES)}')
    if depth_encoding not in DEPTH_ENCODINGS:
        raise ValueError(f'unknown depth encoding {depth_encoding!r}; '
                         f'use one of {", ".join(DEPTH_ENCODINGS)}')
    out_path = Path(out_path)
    if out_path.exists():
        if not overwrite:
            raise DatasetError(out_path, 'output bag already exists (overwrite=True / '
                               '--overwrite replaces it)')
        # Only ever delete what is a bag: a mistyped OUT must not erase a dataset folder.
        if out_path.is_dir() and (out_path / 'metadata.yaml').is_file():
            shutil.rmtree(out_path)
        elif out_path.is_file() and out_path.suffix in ('.mcap', '.db3'):
            out_path.unlink()
        else:
            raise DatasetError(out_path, 'exists and is not a rosbag2 bag; not overwriting it')
    count = len(seq) if max_frames is None else min(len(seq), int(max_frames))
    store = typestore()
    make = _MessageFactory(store)
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    start = time.perf_counter()
    frames = range(count)
    if progress and is_terminal(sys.stderr):     # a bar only where it redraws in place
        from tqdm import tqdm
        frames = tqdm(frames, desc=f'{sequence_name(seq)} -> {out_path.name}',
                      unit='frame')
    try:
        with Writer(out_path, version=9, storage_plugin=plugin) as writer:
            count = _write_frames(writer, store, make, seq, frames, depth_encoding, topics,
                                  out_path)
    except BaseException:
        # A half-written bag would pass for a short recording: remove it.
        shutil.rmtree(out_path, ignore_errors=True)
        raise
    seconds = time.perf_counter() - start
    size = sum(p.stat().st_size for p in out_path.rglob('*') if p.is_file())
    return WriteStats(count, size, seconds)


def _write_frames(writer, store, make: _MessageFactory, seq, frames, depth_encoding: str,
                  topics: TopicNames, out_path: Path) -> int:
    """Write each frame's messages; return how many frames were written."""
    conns = {
        'color': writer.add_connection(topics.color, IMAGE_TYPE, typestore=store),
        'depth': writer.add_connection(topics.depth, IMAGE_TYPE, typestore=store),
        'info': writer.add_connection(topics.camera_info, CAMERA_INFO_TYPE, typestore=store),
        'gt': writer.add_connection(topics.groundtruth, POSE_TYPE, typestore=store),
    }
    last_ns = None
    written = 0
    for i, frame in readable_frames(seq, frames):     # skipped frames: the reader warned
        cam = frame.camera
        if frame.color.shape != (cam.height, cam.width, 3) or frame.depth.shape != (
                cam.height, cam.width):
            raise DatasetError(out_path, f'frame {i}: colour {frame.color.shape} / depth '
                               f'{frame.depth.shape} do not match the camera '
                               f'{cam.width}x{cam.height}; nothing written')
        ns = stamp_to_ns(frame.stamp)
        if last_ns is not None and ns <= last_ns:
            warnings.warn(f'{out_path}: frame {i} stamp {frame.stamp:.6f} s is not after '
                          'the previous one; written as is', stacklevel=3)
        last_ns = ns
        messages = [
            ('info', make.camera_info(ns, cam), CAMERA_INFO_TYPE),
            ('color', make.image(ns, frame.color, 'rgb8'), IMAGE_TYPE),
            ('depth', make.image(ns, frame.depth, depth_encoding), IMAGE_TYPE),
        ]
        if frame.gt_pose is not None and np.all(np.isfinite(frame.gt_pose)):
            messages.append(('gt', make.pose(ns, frame.gt_pose), POSE_TYPE))
        for key, msg, msgtype in messages:
            writer.write(conns[key], ns, store.serialize_cdr(msg, msgtype))
        written += 1
    return written


def resolve_bag_path(path: str | Path) -> Path:
    """Return what rosbags opens: a rosbag2 folder, or a bare .mcap / .db3 file.

    Raises:
        DatasetError: nothing bag-like at `path`.
    """
    path = Path(path)
    if path.is_dir():
        if (path / 'metadata.yaml').is_file():
            return path
        files = sorted(path.glob('*.mcap')) + sorted(path.glob('*.db3'))
        if len(files) == 1:
            return files[0]
        raise DatasetError(path, 'not a rosbag2 bag: no metadata.yaml and '
                           f'{len(files)} .mcap/.db3 files')
    if path.is_file():
        if path.suffix not in ('.mcap', '.db3'):
            raise DatasetError(path, 'not a rosbag2 bag (expected a .mcap or .db3 file or a '
                               'folder with metadata.yaml)')
        return path
    raise DatasetError(path, 'bag does not exist')


def open_reader(path: str | Path):
    """Open a rosbags Reader on a bag, turning every failure into a DatasetError."""
    from rosbags.rosbag2 import Reader

    resolved = resolve_bag_path(path)
    try:
        reader = Reader(resolved)
        reader.open()
    except Exception as exc:  # rosbags raises ReaderError, but also KeyError, struct.error
        raise DatasetError(path, f'corrupt or unreadable bag: {exc}') from None
    return reader


def bag_topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """List a bag's topics as {topic: (message type, message count)}."""
    reader = open_reader(path)
    try:
        return {name: (info.msgtype, info.msgcount) for name, info in reader.topics.items()}
    finally:
        reader.close()


def _describe(topics: dict) -> str:
    return ', '.join(f'{t} ({m}, {n})' for t, (m, n) in sorted(topics.items())) or 'none'


def header_stamp_ns(raw: bytes | memoryview) -> int:
    """Read the header stamp of a CDR message that starts with std_msgs/Header.

    Decoding a whole Image to learn its stamp would copy megabytes per frame; the stamp is
    the first field after the 4-byte encapsulation header.
    """
    little = raw[1] & 1
    sec, nsec = struct.unpack_from('<iI' if little else '>iI', raw, 4)
    return sec * 1_000_000_000 + nsec


class BagSequence(FrameSequence):
    """A rosbag2 bag read back in the sequence protocol (colour paired with depth by stamp).

    Frames are read lazily: indexing fetches the two messages by their log time. Call
    `close()` (or use `with`) to release the file.
    """

    def __init__(self, path: str | Path, topics: TopicNames = TopicNames(),
                 max_dt: float = 0.02, camera: Camera | None = None, strict: bool = False):
        """Index the bag: stamps of colour and depth, the camera and the ground truth.

        Args:
            path: rosbag2 folder, or a bare .mcap / .db3 file.
            topics: topic names to read.
            max_dt: largest colour/depth (and ground truth) stamp difference, seconds.
            camera: intrinsics, instead of the first camera_info.
            strict: raise on a corrupt image message instead of skipping its frame with
                a SkippedFrameWarning (`seq[i]` raises FrameSkipped, iteration steps over
                it; see `FrameSequence`).
        """
        self.path = Path(path)
        self.topics = topics
        self.name = self.path.resolve().name
        self._store = typestore()
        self._undistort = None          # set from camera_info's D (`_camera_from_info`)
        self._reader = open_reader(self.path)
        try:
            self._index(max_dt, camera)
            self._init_skipping(strict)
        except Exception:
            self.close()
            raise

    def _connections(self, topic: str, what: str, want: str, required: bool = True) -> list:
        conns = [c for c in self._reader.connections if c.topic == topic]
        if not conns and required:
            available = {n: (i.msgtype, i.msgcount) for n, i in self._reader.topics.items()}
            raise DatasetError(self.path, f'{what} topic {topic!r} is not in the bag; it has: '
                               f'{_describe(available)}')
        wrong = [c.msgtype for c in conns if c.msgtype != want]
        if wrong:
            raise DatasetError(self.path, f'{what} topic {topic!r} has type {wrong[0]}, '
                               f'expected {want}')
        return conns

    def _index(self, max_dt: float, camera: Camera | None) -> None:
        t = self.topics
        color = self._connections(t.color, 'colour', IMAGE_TYPE)
        depth = self._connections(t.depth, 'depth', IMAGE_TYPE)
        info = self._connections(t.camera_info, 'camera_info', CAMERA_INFO_TYPE,
                                 required=camera is None)
        try:
            gt = self._connections(t.groundtruth, 'ground truth', POSE_TYPE, required=False)
        except DatasetError as exc:
            warnings.warn(f'{exc}; ignoring it', stacklevel=3)
            gt = []
        stamps = {t.color: [], t.depth: []}  # topic -> [(header ns, log ns)]
        gt_ns, gt_T = [], []
        try:
            for conn, log_ns, raw in self._reader.messages(connections=color + depth + info + gt):
                if conn.topic in stamps:
                    stamps[conn.topic].append((header_stamp_ns(raw), log_ns))
                elif conn.topic == t.camera_info:
                    if camera is None:
                        camera = self._camera_from_info(raw)
                else:
                    msg = self._store.deserialize_cdr(raw, POSE_TYPE)
                    gt_ns.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
                    gt_T.append(_pose_matrix(msg.pose))
        except DatasetError:
            raise
        except Exception as exc:
            raise DatasetError(self.path, f'corrupt bag while indexing: {exc}') from None
        if camera is None:
            raise DatasetError(self.path, f'camera_info topic {t.camera_info!r} has no messages')
        self.camera = camera
        color_msgs, depth_msgs = stamps[t.color], stamps[t.depth]
        c_stamps = np.array([s for s, _ in color_msgs], dtype=np.int64)
        d_stamps = np.array([s for s, _ in depth_msgs], dtype=np.int64)
        pairs = associate(c_stamps / 1e9, d_stamps / 1e9, max_dt)
        if not pairs:
            raise DatasetError(self.path, f'no colour message on {t.color!r} has a depth '
                               f'message on {t.depth!r} within {max_dt} s '
                               f'({len(c_stamps)} colour, {len(d_stamps)} depth)')
        if np.any(np.diff([c_stamps[i] for i, _ in pairs]) < 0):
            warnings.warn(f'{self.path}: colour stamps on {t.color!r} are out of order; '
                          'frames are sorted by stamp', stacklevel=3)
            pairs.sort(key=lambda p: c_stamps[p[0]])
        self.unmatched_color = len(c_stamps) - len(pairs)
        self._conns = (color, depth)
        self._color_log = [color_msgs[i][1] for i, _ in pairs]
        self._depth_log = [depth_msgs[j][1] for _, j in pairs]
        self._color_ns = [int(c_stamps[i]) for i, _ in pairs]
        self._depth_ns = [int(d_stamps[j]) for _, j in pairs]
        self.stamps = np.array(self._color_ns, dtype=np.float64) / 1e9
        if gt_ns:
            order = np.argsort(gt_ns, kind='stable')
            self.gt_poses = interpolate_poses(np.array(gt_ns)[order] / 1e9,
                                              np.array(gt_T)[order], self.stamps, max_dt)
        else:
            self.gt_poses = None

    def _camera_from_info(self, raw) -> Camera:
        msg = self._store.deserialize_cdr(raw, CAMERA_INFO_TYPE)
        K = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
        if K[0, 0] <= 0 or K[1, 1] <= 0 or msg.width == 0 or msg.height == 0:
            raise DatasetError(self.path, f'camera_info on {self.topics.camera_info!r} is '
                               f'empty (K={K.reshape(-1).tolist()}, {msg.width}x{msg.height})')
        camera = Camera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], int(msg.width), int(msg.height))
        topic = self.topics.camera_info
        check_camera(camera, self.path, fields={
            'fx': f'{topic} K[0] (fx)', 'fy': f'{topic} K[4] (fy)', 'cx': f'{topic} K[2] (cx)',
            'cy': f'{topic} K[5] (cy)', 'width': f'{topic} width',
            'height': f'{topic} height'})
        if np.any(np.asarray(msg.d) != 0):
            try:
                self._undistort = undistorter_for(camera, msg.distortion_model, msg.d)
            except ValueError as exc:
                warnings.warn(f'{self.path}: camera_info distortion is not usable ({exc}); '
                              'images are used as they are', stacklevel=4)
        return camera

    def _fetch(self, conns: list, log_ns: int, header_ns: int):
        # A log time can be shared by several messages of a topic: pick ours by its stamp.
        for _, _, raw in self._reader.messages(connections=conns, start=log_ns,
                                               stop=log_ns + 1):
            if header_stamp_ns(raw) == header_ns:
                return self._store.deserialize_cdr(raw, IMAGE_TYPE)
        raise DatasetError(self.path, f'message of {conns[0].topic!r} at {log_ns} ns vanished')

    def _decode(self, msg, topic: str, kinds: tuple[str, ...]) -> np.ndarray:
        if msg.encoding not in kinds:
            raise DatasetError(self.path, f'topic {topic!r} has encoding {msg.encoding!r}; '
                               f'supported: {", ".join(kinds)}')
        try:
            return decode_image(msg.height, msg.width, msg.encoding, msg.step,
                                bool(msg.is_bigendian), msg.data)
        except ValueError as exc:
            raise DatasetError(self.path, f'topic {topic!r}: {exc}') from None

    def _images(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        if self._reader is None:
            raise DatasetError(self.path, 'bag is closed')
        color_conns, depth_conns = self._conns
        try:
            color_msg = self._fetch(color_conns, self._color_log[i], self._color_ns[i])
            depth_msg = self._fetch(depth_conns, self._depth_log[i], self._depth_ns[i])
        except DatasetError:
            raise
        except Exception as exc:
            raise DatasetError(self.path, f'corrupt message at frame {i}: {exc}') from None
        color = self._decode(color_msg, self.topics.color, ('rgb8', 'bgr8', 'mono8'))
        if color.ndim == 2:
            color = np.repeat(color[..., None], 3, axis=2)
        depth = self._decode(depth_msg, self.topics.depth, ('16UC1', 'mono16', '32FC1'))
        size = (self.camera.height, self.camera.width)
        for topic, image in ((self.topics.color, color), (self.topics.depth, depth)):
            if image.shape[:2] != size:
                raise DatasetError(self.path, f'topic {topic!r} image is {image.shape[1]}x'
                                   f'{image.shape[0]}, camera_info says {size[1]}x{size[0]}')
        if self._undistort is not None:
            color, depth = self._undistort.images(color, depth)
        return color, depth

    def close(self) -> None:
        """Release the bag file."""
        reader, self._reader = getattr(self, '_reader', None), None
        if reader is not None:
            reader.close()

    def __enter__(self) -> BagSequence:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def _pose_matrix(pose) -> np.ndarray:
    T = np.eye(4)
    q = pose.orientation
    T[:3, :3] = quat_to_rotation([q.x, q.y, q.z, q.w])
    T[:3, 3] = [pose.position.x, pose.position.y, pose.position.z]
    return T
