# Tracker node: ros2 run mmdslam_ros tracker --ros-args --params-file config/tracker.yaml
# Mirrors the config dataclasses field by field (test/test_config_yaml.py checks);
# regenerate with: python -m mmdslam_ros.nodes.params
tracker:
  ros__parameters:
    # --- node (TrackerNodeConfig) ---
    color_topic: '/camera/color/image_raw'  # colour image (rgb8 / bgr8 / mono8)
    depth_topic: '/camera/aligned_depth_to_color/image_raw'  # 16UC1 mm or 32FC1 m
    camera_info_topic: '/camera/color/camera_info'  # intrinsics of the colour image
    approx_sync: true                     # pair colour/depth within a slop (False: exact)
    approx_sync_max_interval: 0.02        # largest colour/depth stamp gap paired (s)
    queue_size: 10                        # per-topic queue of the synchroniser and QoS depth
    sensor_qos: true                      # best-effort sensor QoS (False: reliable, keep all)
    map_frame: 'map'                      # REP 105 map: poses, paths, lines, map points
    odom_frame: 'odom'                    # REP 105 odom (continuous; parent of base_frame)
    base_frame: 'base_link'               # robot body frame (x forward, z up)
    camera_optical_frame: 'camera_color_optical_frame'  # colour optical frame (~/odom child)
    world_frame: 'slam_world'             # tracker's own frame (1st camera): bundles, map.ply
    publish_tf: true                      # broadcast TF (needs tf2_ros, i.e. a ROS install)
    publish_camera_tf: true               # static base->camera from base_to_camera_* (False: TF)
    base_to_camera_x: 0.0                 # camera optical frame in base_frame: x (m)
    base_to_camera_y: 0.0                 # ... y (m)
    base_to_camera_z: 0.0                 # ... z (m)
    base_to_camera_roll: -1.5707963267948966  # ... roll (rad; -pi/2: optical axes)
    base_to_camera_pitch: 0.0             # ... pitch (rad)
    base_to_camera_yaw: -1.5707963267948966  # ... yaw (rad; -pi/2: optical axes)
    max_pending_frames: 2                 # frames queued for the tracker; oldest dropped
    publish_map_every_n: 5                # frames between ~/lines, ~/map_points, ~/path
    warn_period_s: 5.0                    # one warning per kind at most this often (s)
    bundle_qos_depth: 100                 # keyframes kept for late mappers (transient local)
    output_dir: 'results/tracker'         # where ~/save_map writes trajectory and lines
    diagnostics_period_s: 1.0             # /diagnostics period (s, node clock; 0 = off)
    tracker_process: true                 # Tracker core in a child process (False: in here)
    # --- tracker core (TrackerConfig): FeatureConfig ---
    use_lines: true                       # PLFC switch (Table III): line detection + residuals
    n_features: 1000                      # ORB features kept per frame
    scale_factor: 1.2                     # ORB pyramid scale between levels
    n_levels: 8                           # ORB pyramid levels
    fast_threshold: 12                    # FAST corner threshold (lower = more candidates)
    grid_cell: 40                         # cell size (px at 640 wide) for spreading features
    depth_edge_radius: 4.0                # keypoint depth: median of this window (px at 640)
    depth_edge_jump: 0.04                 # ... refused (2D row only) above this relative jump
    min_line_length: 25.0                 # shortest kept line segment (px at 640 wide)
    max_lines: 80                         # longest line segments kept per frame (caps LBD cost)
    line_samples: 16                      # depth samples along a segment for its 3D fit
    line_min_valid: 0.6                   # fraction of the segment whose depth must fit the line
    line_fit_tol: 0.02                    # 3D line-fit inlier distance (m at 1 m depth)
    line_edge_gate: true                  # lines across a depth jump: image term only
    line_descriptor: lbd                  # package LBD (C++); opencv: cv2.line_descriptor
    # --- tracker core (TrackerConfig): MatchingConfig ---
    match_radius_coarse: 15.0             # projection search radius after a motion prediction
    match_radius_fine: 4.0                # projection search radius after the first pose fit
    match_max_hamming: 60                 # largest ORB Hamming distance accepted
    match_ratio: 0.9                      # best / second-best ratio for ORB matches
    line_max_hamming: 72                  # largest LBD Hamming distance (80 with opencv)
    line_ratio: 0.9                       # best / second-best ratio for LBD matches
    line_max_angle_deg: 10.0              # largest angle between a predicted and detected line
    line_max_dist: 15.0                   # largest distance of a detected line to the prediction
    # --- tracker core (TrackerConfig): TrackingConfig ---
    depth_min: 0.1                        # nearest usable depth (m)
    depth_max: 8.0                        # farthest usable depth (m)
    min_inliers: 20                       # fewer pose inliers than this means tracking is lost
    min_features: 30                      # fewer ORB features than this skips the frame
    min_valid_depth: 0.01                 # fraction of valid depth pixels below which frame skips
    reloc_keyframes: 8                    # candidate keyframes tried when relocalising
    reloc_min_inliers: 30                 # PnP inliers needed to accept a relocalisation
    motion_prior_sigma_m: 0.01            # constant-velocity prior per frame (m; 0 = off)
    motion_prior_sigma_deg: 1.0           # ... its rotation std (degrees)
    color_registration: 'off'             # 'off', 'auto' (estimated on the first frame), 'fixed'
    color_scale: 1.0                      # 'fixed': colour focal length / given focal length
    color_shift_x: 0.0                    # 'fixed': colour principal point shift (px at 640)
    color_shift_y: 0.0                    # 'fixed': ... vertical (px at 640)
    # --- tracker core (TrackerConfig): KeyframeConfig ---
    kf_ratio: 0.85                        # new keyframe when tracked < ratio x reference's
    kf_max_frames: 10                     # new keyframe at least every this many frames
    kf_min_frames: 2                      # no new keyframe within this many frames of the last
    kf_line_ratio: 0.4                    # new keyframe when tracked lines < ratio x reference's
    # --- tracker core (TrackerConfig): BAConfig ---
    bf: 40.0                              # baseline x fx (px*m) for the virtual right coordinate
    depth_sigma: 0.0015
    line_omega: 0.05                      # weight of the endpoint term d_P (eq. 6); see config.py
    line_2d_sigma: 0.35                   # std of endpoint-to-line distances (px, eq. 3): subpixel
    line_3d_sigma: 0.02                   # std of the 3D line error (m), its information scale
    line_reliability: false               # weigh each map line by its BA residuals (see config.py)
    local_window: 10                      # keyframes optimised in local BA (and most fixed)
    ba_iterations: 5                      # LM iterations of local BA
    pose_iterations: 3                    # LM iterations per pose-only round
    pose_rounds: 3                        # chi2 outlier-rejection rounds of pose-only optimisation
    cull_min_ratio: 0.25                  # cull points found in fewer than this of visible frames
    kf_cull_ratio: 0.9                    # retire a keyframe this fraction redundant (0 = off)
    kf_cull_observers: 3                  # ... redundant: seen by this many other keyframes
    kf_cull_max_depth: 3.0                # ... of its points closer than this (m)
    local_mapping_thread: true            # run local mapping on its own thread (False: inline)
    ba_child_process: true
    ba_child_nice: 5                      # niceness added to the BA child process
    global_ba_iterations: 10              # LM iterations of global BA (eq. 8)
    pose_graph_backend: 'gtsam'           # 'gtsam' or 'lm' (own LM), see bench_graph
    pose_graph_iterations: 20             # LM iterations of the loop pose graph
    # --- tracker core (TrackerConfig): LoopConfig ---
    use_loop_closing: true                # detect loops, correct them, then run global BA
    vocabulary_path: ''                   # ORB vocabulary .npz from train_vocabulary ('' = shipped)
    loop_min_gap: 15                      # candidates are at least this many keyframes older
    loop_min_score: 0.02                  # least bag-of-words similarity of a candidate
    loop_candidates: 3                    # best-scoring places verified per keyframe
    loop_consistency: 2                   # consecutive keyframes that must find the same place
    loop_min_matches: 20                  # ORB descriptor matches a candidate needs for PnP
    loop_min_seed_inliers: 20             # PnP + depth inliers of the seed pose
    loop_search_radius: 10.0              # guided search radius from the seed (px at 640)
    loop_min_inliers: 40                  # inliers after the guided search that accept a loop
    loop_fuse_radius: 4.0                 # search radius (px at 640 wide) when fusing landmarks
    loop_global_ba: true                  # global BA after each corrected loop
    global_ba_growth: 0.0                 # global BA without a loop once the map grew this much (0: off)
    global_ba_min_keyframes: 20           # ... and by at least this many keyframes
    # --- tracker core (TrackerConfig): DenseConfig ---
    dense_gaps: 2                         # ICP edges to the next this many keyframes (0 = off)
    dense_sigma_m: 0.003                  # std of an ICP edge: translation (m)
    dense_sigma_deg: 0.15                 # ... rotation (degrees)
    dense_odometry_sigma_m: 0.0025        # std of a BA relative pose: translation (m)
    dense_odometry_sigma_deg: 0.15        # ... rotation (degrees)
    dense_max_step_m: 0.05                # an ICP edge this far from the BA's is dropped (m)
    dense_max_step_deg: 3.0               # ... or this far in rotation (degrees)
    dense_covis_min: 100                  # covisible keyframe pairs keep the BA's relative pose
