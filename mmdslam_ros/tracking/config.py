"""Tracker configuration: every tunable of the point-line tracker (paper §III-A).

One frozen dataclass per component (STYLE §2), gathered in `TrackerConfig`; each part
of the tracker receives only its own section (the extractor `features`, the back end
`ba`, `loop` and `dense`, ...). Parameter names stay flat and unique: a field keeps the
name it has as a ROS parameter, a key of `config/tracker.yaml` and a `--set NAME=VALUE`
override, and `mmdslam_ros.config` maps those flat names to their sections
(`config_from_dict`, `config_to_dict`, `TrackerConfig.replace`).
Pixel radii are given for 640 px wide images and scaled with the image width.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from mmdslam_ros.config import config_replace


@dataclass(frozen=True)
class FeatureConfig:
    """ORB points and EDLines + LBD lines of one frame (tracking/features.py)."""

    use_lines: bool = True              # PLFC switch (Table III): line detection + residuals
    n_features: int = 1000              # ORB features kept per frame
    scale_factor: float = 1.2           # ORB pyramid scale between levels
    n_levels: int = 8                   # ORB pyramid levels
    fast_threshold: int = 12            # FAST corner threshold (lower = more candidates)
    grid_cell: int = 40                 # cell size (px at 640 wide) for spreading features
    depth_edge_radius: float = 4.0      # keypoint depth: median of this window (px at 640)
    depth_edge_jump: float = 0.04       # ... refused (2D row only) above this relative jump
    min_line_length: float = 25.0       # shortest kept line segment (px at 640 wide)
    max_lines: int = 80                 # longest line segments kept per frame (caps LBD cost)
    line_samples: int = 16              # depth samples along a segment for its 3D fit
    line_min_valid: float = 0.6         # fraction of the segment whose depth must fit the line
    line_fit_tol: float = 0.02          # 3D line-fit inlier distance (m at 1 m depth)
    # A segment across which depth jumps by more than depth_edge_jump (an occluding
    # contour) keeps only its image term (eq. 3), as a keypoint on a depth edge does.
    line_edge_gate: bool = True
    # 'lbd': the package's LBD (tracking/line_descriptor.py, C++); 'opencv': OpenCV's
    # cv2.line_descriptor (about 6x slower; its descriptors differ, so maps do not mix).
    line_descriptor: str = 'lbd'


@dataclass(frozen=True)
class MatchingConfig:
    """Matching by projection and descriptor (tracking/matching.py)."""

    match_radius_coarse: float = 15.0   # projection search radius after a motion prediction
    match_radius_fine: float = 4.0      # projection search radius after the first pose fit
    match_max_hamming: int = 60         # largest ORB Hamming distance accepted
    match_ratio: float = 0.9            # best / second-best ratio for ORB matches
    line_max_hamming: int = 72          # largest LBD Hamming distance accepted (opencv: 80)
    line_ratio: float = 0.9             # best / second-best ratio for LBD matches
    line_max_angle_deg: float = 10.0    # largest angle between a predicted and detected line
    line_max_dist: float = 15.0         # largest distance of a detected line to the prediction


@dataclass(frozen=True)
class TrackingConfig:
    """The frame tracker: input checks, loss, relocalisation, colour registration."""

    depth_min: float = 0.1              # nearest usable depth (m)
    depth_max: float = 8.0              # farthest usable depth (m)
    min_inliers: int = 20               # fewer pose inliers than this means tracking is lost
    min_features: int = 30              # fewer ORB features than this skips the frame
    min_valid_depth: float = 0.01       # fraction of valid depth pixels below which frame skips
    reloc_keyframes: int = 8            # candidate keyframes tried when relocalising
    reloc_min_inliers: int = 30         # PnP inliers needed to accept a relocalisation
    # Constant-velocity motion prior in each frame's pose fit (ba_problem.motion_prior):
    # the std of the prediction's error per frame; 0 switches the prior off. A hand-held
    # or robot-mounted camera changes its velocity by little between frames, so a fit
    # that many inliers support barely feels it, while a fit on a few dozen (blur, a
    # texture-poor view) cannot wander centimetres away from the motion on their word.
    # --deterministic --final-ba, lines on / off, without -> with: loop_room 0.685 ->
    # 0.519 / 0.443 -> 0.412 cm, largest jump 16.3 -> 1.7 / 2.2 -> 2.1 cm; atlanta 0.093
    # -> 0.093, office 0.099 -> 0.097, lowtex 0.194 -> 0.188, 7-Scenes 1.632 -> 1.687 cm.
    motion_prior_sigma_m: float = 0.01
    motion_prior_sigma_deg: float = 1.0
    # Colour/depth registration (mmdslam_ros/registration.py): depth of a sensor whose two
    # images are not registered is warped into the colour image, which is then tracked
    # with the colour camera's intrinsics (focal s f, principal point shifted by t).
    color_registration: str = 'off'     # 'off', 'auto' (estimated on the first frame), 'fixed'
    color_scale: float = 1.0            # 'fixed': colour focal length / given focal length
    color_shift_x: float = 0.0          # 'fixed': colour principal point shift (px at 640)
    color_shift_y: float = 0.0          # 'fixed': ... vertical (px at 640)


@dataclass(frozen=True)
class KeyframeConfig:
    """When the frame tracker makes a keyframe (ORB-SLAM's rules)."""

    kf_ratio: float = 0.85              # new keyframe when tracked < ratio x reference's
    kf_max_frames: int = 10             # new keyframe at least every this many frames
    kf_min_frames: int = 2              # no new keyframe within this many frames of the last
    kf_line_ratio: float = 0.4          # new keyframe when tracked lines < ratio x reference's


@dataclass(frozen=True)
class BAConfig:
    """The error terms (eqs. 1-6) and every optimiser over them; local mapping."""

    bf: float = 40.0                    # baseline x fx (px*m) for the virtual right coordinate
    # Depth noise std at 1 m (m, grows with z^2), the information of the RGB-D row: Kinect
    # v1's is 1.4 mm (Khoshelham & Elberink 2012), as in the synthetic sensor. 3 mm gave
    # 2.03 / 0.125 / 0.140 / 0.216 cm ATE (7-Scenes / atlanta / office / lowtex, lines on,
    # --deterministic), 1.5 mm gives 1.90 / 0.108 / 0.105 / 0.264 cm.
    depth_sigma: float = 0.0015
    # Weight omega of the endpoint term d_P in eq. 6 (the paper: omega in [0, 1]). d_P pulls
    # each map endpoint to where this frame's segment happens to end, but segment ends are
    # not repeatable (EDLines breaks and clips them differently each frame, the image border
    # cuts them), so the pull runs along the line into the poses; the perpendicular d_3D
    # keeps the depth. Small, not 0: it holds a map line's endpoints apart (docs/design.md).
    # --deterministic, lines on, 0.5 -> 0.05: loop_room seeds 0 / 1 0.489 / 0.340 -> 0.313 /
    # 0.408 cm (lines off 0.46 / 0.508), atlanta 0.0853 -> 0.089, office 0.0976 -> 0.101,
    # lowtex 0.186 -> 0.185, 7-Scenes 1.70 -> 1.66 cm (BENCHMARKS).
    line_omega: float = 0.05
    line_2d_sigma: float = 0.35         # std of endpoint-to-line distances (px, eq. 3): subpixel
    line_3d_sigma: float = 0.02         # std of the 3D line error (m), its information scale
    # Weigh each map line by the noise its BA residuals show (tracking/line_reliability.py).
    line_reliability: bool = False
    local_window: int = 10              # keyframes optimised in local BA (and most fixed)
    ba_iterations: int = 5              # LM iterations of local BA
    pose_iterations: int = 3            # LM iterations per pose-only round
    pose_rounds: int = 3                # chi2 outlier-rejection rounds of pose-only optimisation
    cull_min_ratio: float = 0.25        # cull points found in fewer than this of visible frames
    # Keyframe culling after each local BA (tracking/keyframe_culling.py, ORB-SLAM's rule):
    # a keyframe whose close points are this fraction redundant is retired (0 = off).
    kf_cull_ratio: float = 0.9
    kf_cull_observers: int = 3          # ... redundant: seen by this many other keyframes
    kf_cull_max_depth: float = 3.0      # ... close: depth up to this (m; ORB-SLAM's 40 bf)
    local_mapping_thread: bool = True   # run local mapping on its own thread (False: inline)
    # With local mapping on its thread: solve local and global BA in a child process
    # (tracking/ba_process.py), so the solve never holds the tracking thread's GIL.
    ba_child_process: bool = True
    # Niceness added to that child: on a machine with fewer cores than runnable threads
    # the frame being tracked gets the core first and BA fills the gaps (0: equal).
    # 7-Scenes piece, 2 cores, niceness 0 / 5 / 10: 18.3 / 21.6 / 23.4 FPS, p95 88 / 68 /
    # 63 ms, local BA after 71 / 63 / 37 of ~78 keyframes (one run each, a loaded host).
    ba_child_nice: int = 5
    global_ba_iterations: int = 10      # LM iterations of global BA (eq. 8)
    pose_graph_backend: str = 'gtsam'   # 'gtsam' or 'lm' (own LM), see bench_graph
    pose_graph_iterations: int = 20     # LM iterations of the loop pose graph


@dataclass(frozen=True)
class LoopConfig:
    """Loop closing and the global BA after a loop (tracking/loop_closing.py)."""

    use_loop_closing: bool = True       # detect loops, correct them, then run global BA
    vocabulary_path: str = ''           # ORB vocabulary .npz from train_vocabulary ('' = shipped)
    loop_min_gap: int = 15              # candidates are at least this many keyframes older
    loop_min_score: float = 0.02        # least bag-of-words similarity of a candidate
    loop_candidates: int = 3            # best-scoring places verified per keyframe
    loop_consistency: int = 2           # consecutive keyframes that must find the same place
    # Verification as ORB-SLAM's (20 seed matches and inliers, a guided search, then 40):
    # a revisit seen from 0.4 m and 20 degrees away shares 40-75 descriptor matches and
    # 6-48 PnP inliers on real Kinect frames, and the one-shot 40/40 test refused them all.
    loop_min_matches: int = 20          # ORB descriptor matches a candidate needs for PnP
    loop_min_seed_inliers: int = 20     # PnP + depth inliers of the seed pose
    loop_search_radius: float = 10.0    # guided search radius from the seed (px at 640)
    loop_min_inliers: int = 40          # inliers after the guided search that accept a loop
    loop_fuse_radius: float = 4.0       # search radius (px at 640 wide) when fusing landmarks
    loop_global_ba: bool = True         # global BA after each corrected loop
    # Global BA without a loop, once the map has grown since the last one (a loop's
    # included) by this factor and by global_ba_min_keyframes: local BA's window leaves
    # the rest of the map where it was, and a loop is not found on every revisit. The
    # geometric schedule keeps its total cost a few times that of the last one. Off (0):
    # at 1.5, threaded, loop_room 0.535 -> 0.453 cm but the 7-Scenes piece 39.3 -> 30.9
    # FPS, p95 43.2 -> 53.6 ms at equal ATE (median of 3, alternating; BENCHMARKS).
    global_ba_growth: float = 0.0
    global_ba_min_keyframes: int = 20


@dataclass(frozen=True)
class DenseConfig:
    """Dense keyframe edges after global BA (tracking/dense_refine.py).

    Point-to-plane ICP of each keyframe's depth onto its next dense_gaps keyframes (0 =
    off), in a pose graph with the BA's relative poses (their std below). 7-Scenes,
    `--final-ba`: 1.92 -> 1.72 cm; the mapper moves each Gaussian with its keyframe and
    re-trains the moved keyframes (docs/design.md#tracking; BENCHMARKS.md).
    """

    dense_gaps: int = 2                 # ICP edges to the next this many keyframes (0 = off)
    dense_sigma_m: float = 0.003            # std of an ICP edge: translation (m)
    dense_sigma_deg: float = 0.15           # ... rotation (degrees)
    dense_odometry_sigma_m: float = 0.0025  # std of a BA relative pose: translation (m)
    dense_odometry_sigma_deg: float = 0.15  # ... rotation (degrees)
    dense_max_step_m: float = 0.05      # an ICP edge this far from the BA's is dropped (m)
    dense_max_step_deg: float = 3.0     # ... or this far in rotation (degrees)
    # Keyframe pairs sharing this many map points, further apart than local_window, keep
    # the BA's relative pose in the graph, as ORB-SLAM's essential graph (0: the chain alone).
    dense_covis_min: int = 100


@dataclass(frozen=True)
class TrackerConfig:
    """Tunables of the point-line RGB-D tracker (defaults as ORB-SLAM3 / PLVS RGB-D).

    The frame tracker reads `features`, `matching`, `tracking`, `keyframes` and the error
    model of `ba`; the back end (`tracking.backend.BackEnd`) reads `ba`, `loop`, `dense`.
    """

    features: FeatureConfig = field(default_factory=FeatureConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    ba: BAConfig = field(default_factory=BAConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    dense: DenseConfig = field(default_factory=DenseConfig)

    def replace(self, **values) -> TrackerConfig:
        """Return a copy with fields changed by their flat names (e.g. use_lines=False).

        Raises:
            ValueError: an unknown name, or a value of the wrong kind (the message names it).
        """
        return config_replace(self, **values)
