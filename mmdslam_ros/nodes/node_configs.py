"""The node parameters of the tracker and mapper nodes (DESIGN §4, STYLE §2).

Plain frozen dataclasses, no rclpy: `nodes.params` declares them as ROS parameters,
`nodes.param_files` writes config/*.yaml from them, and launch-file tests read them,
without importing a node (and so without the tracking or mapping core).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TrackerNodeConfig:
    """Parameters of the tracker node itself (the core's are in TrackerConfig)."""

    color_topic: str = '/camera/color/image_raw'  # colour image (rgb8 / bgr8 / mono8)
    depth_topic: str = '/camera/aligned_depth_to_color/image_raw'  # 16UC1 mm or 32FC1 m
    camera_info_topic: str = '/camera/color/camera_info'  # intrinsics of the colour image
    approx_sync: bool = True               # pair colour/depth within a slop (False: exact)
    approx_sync_max_interval: float = 0.02  # largest colour/depth stamp gap paired (s)
    queue_size: int = 10                   # per-topic queue of the synchroniser and QoS depth
    sensor_qos: bool = True                # best-effort sensor QoS (False: reliable, keep all)
    map_frame: str = 'map'                 # REP 105 map: poses, paths, lines, map points
    odom_frame: str = 'odom'               # REP 105 odom (continuous; parent of base_frame)
    base_frame: str = 'base_link'          # robot body frame (x forward, z up)
    camera_optical_frame: str = 'camera_color_optical_frame'  # colour optical frame (~/odom child)
    world_frame: str = 'slam_world'        # tracker's own frame (1st camera): bundles, map.ply
    publish_tf: bool = True                # broadcast TF (needs tf2_ros, i.e. a ROS install)
    publish_camera_tf: bool = True         # static base->camera from base_to_camera_* (False: TF)
    base_to_camera_x: float = 0.0          # camera optical frame in base_frame: x (m)
    base_to_camera_y: float = 0.0          # ... y (m)
    base_to_camera_z: float = 0.0          # ... z (m)
    base_to_camera_roll: float = -1.5707963267948966  # ... roll (rad; -pi/2: optical axes)
    base_to_camera_pitch: float = 0.0      # ... pitch (rad)
    base_to_camera_yaw: float = -1.5707963267948966  # ... yaw (rad; -pi/2: optical axes)
    max_pending_frames: int = 2            # frames queued for the tracker; oldest dropped
    publish_map_every_n: int = 5           # frames between ~/lines, ~/map_points, ~/path
    warn_period_s: float = 5.0             # one warning per kind at most this often (s)
    bundle_qos_depth: int = 100            # keyframes kept for late mappers (transient local)
    output_dir: str = 'results/tracker'    # where ~/save_map writes trajectory and lines
    diagnostics_period_s: float = 1.0      # /diagnostics period (s, node clock; 0 = off)
    tracker_process: bool = True           # Tracker core in a child process (False: in here)


# Node parameters applied as soon as they are set; the rest take effect at ~/reset.
LIVE_PARAMETERS = {'max_pending_frames', 'publish_map_every_n', 'warn_period_s', 'output_dir'}
TRACKER_RANGES = {'approx_sync_max_interval': (0.0, 1.0), 'queue_size': (1, 10000),
                  'max_pending_frames': (1, 10_000_000), 'publish_map_every_n': (1, 100000),
                  'bundle_qos_depth': (50, 100000), 'diagnostics_period_s': (0.0, 3600.0),
                  **{f'base_to_camera_{a}': (-1000.0, 1000.0) for a in 'xyz'},
                  **{f'base_to_camera_{a}': (-7.0, 7.0) for a in ('roll', 'pitch', 'yaw')}}


@dataclass(frozen=True)
class MapperNodeConfig:
    """Parameters of the mapper node itself (the core's are in MapperConfig)."""

    render_rate_hz: float = 1.0        # ~/render publication rate (0 = off)
    bundle_timeout_s: float = 30.0     # a bundle still missing a part after this is dropped
    output_dir: str = 'results/mapper'  # where ~/save_map and shutdown write map.ply
    save_on_shutdown: bool = True      # write map.ply when the node shuts down
    train_when_idle: bool = True       # keep training between keyframes (False: fixed budget)
    train_chunk: int = 10              # iterations per training step of the worker
    bundle_qos_depth: int = 100        # history of the keyframe topics (transient local)
    stats_period_s: float = 1.0        # ~/stats publication period (s)
    warn_period_s: float = 5.0         # one warning per kind at most this often (s)
    torch_threads: int = 0             # torch intra-op threads (0 = torch's default; settable)
    # Added to the training thread's niceness at start-up (Linux: that thread and the torch
    # threads it starts; leading its own session, its autogroup's too; 0 = unchanged): a
    # mapper beside a live tracker yields the CPU to it (`mmdslam run` uses 10).
    training_nice: int = 0
    # For when no new keyframes come; `mmdslam run` sets it once the last frame is tracked.
    refine_all_keyframes: bool = False  # train all keyframes alike, not the recent ones (settable)
    # No density control or conversion, training only (`Mapper.settled`); `mmdslam run` sets
    # it for the last part of its refinement.
    settle: bool = False               # the map only trains, no edits (settable)
    map_file: str = ''                 # PLY ~/load_map reads ('' = output_dir/map.ply)
    diagnostics_period_s: float = 1.0  # /diagnostics period (s, node clock; 0 = off)


MAPPER_RANGES = {'render_rate_hz': (0.0, 100.0), 'bundle_timeout_s': (0.1, 3600.0),
                 'train_chunk': (1, 100000), 'bundle_qos_depth': (50, 100000),
                 'stats_period_s': (0.05, 3600.0), 'torch_threads': (0, 256),
                 'training_nice': (0, 19), 'diagnostics_period_s': (0.0, 3600.0)}
