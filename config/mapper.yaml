# Mapper node: ros2 run mmdslam_ros mapper --ros-args --params-file config/mapper.yaml
# Mirrors the config dataclasses field by field (test/test_config_yaml.py checks);
# regenerate with: python -m mmdslam_ros.nodes.params
mapper:
  ros__parameters:
    # --- node (MapperNodeConfig) ---
    render_rate_hz: 1.0                   # ~/render publication rate (0 = off)
    bundle_timeout_s: 30.0                # a bundle still missing a part after this is dropped
    output_dir: 'results/mapper'          # where ~/save_map and shutdown write map.ply
    save_on_shutdown: true                # write map.ply when the node shuts down
    train_when_idle: true                 # keep training between keyframes (False: fixed budget)
    train_chunk: 10                       # iterations per training step of the worker
    bundle_qos_depth: 100                 # history of the keyframe topics (transient local)
    stats_period_s: 1.0                   # ~/stats publication period (s)
    warn_period_s: 5.0                    # one warning per kind at most this often (s)
    torch_threads: 0                      # torch intra-op threads (0 = torch's default; settable)
    training_nice: 0                      # added to the training thread's niceness (and, leading its own session, its autogroup's)
    refine_all_keyframes: false           # train all keyframes alike, not the recent ones (settable)
    settle: false                         # the map only trains: no density control or conversion (settable)
    map_file: ''                          # PLY ~/load_map reads ('' = output_dir/map.ply)
    diagnostics_period_s: 1.0             # /diagnostics period (s, node clock; 0 = off)
    # --- mapper core (MapperConfig) ---
    use_multimeta: true                   # MMGE: typed Gaussians, TSS conversion, typed split/merge
    use_structural_losses: true           # SSO: shape (eqs. 16-17) and direction (eq. 18) losses
    lambda_depth: 0.1                     # weight of the L1 depth loss
    lambda_ssim: 0.2                      # weight of D-SSIM inside the colour loss
    lambda_shape: 0.0                     # weight of the shape loss (eqs. 16-17)
    lambda_dir: 0.2                       # weight of the direction loss
    conversion_interval: 100              # iterations between TSS reclassifications
    tss_n: 2                              # promote Weak -> Stable when TSS reaches this
    line_ratio: 3.0                       # line when s_max / s_mid exceeds this
    surface_ratio: 3.0                    # surface when s_mid / s_min exceeds this (and not line)
    point_ratio: 1.5                      # promote a point only if s_max / s_min is below this
    tss_min_seen: 10                      # training renders since last classification to count
    pair_ratio: 1.5                       # promote if line s_mid/s_min (surf. s_max/s_mid) < this
    split_phi: 1.0                        # eq. 13 scaling factor phi of typed splits
    merge_distance: 0.02                  # metres: neighbourhood (voxel) size for merging
    merge_scale: 0.01                     # metres: only Stable ones with dominant scale below merge
    max_merges: 2000                      # bound on merges per densification step (CPU cost)
    dir_radius: 0.05                      # metres: nearest 3D segment search radius (eq. 18)
    atlanta_snap_deg: 5.0                 # guide to an Atlanta direction only within this angle
    dir_stable_only: true                 # direction loss on Stable lines/surfaces only (typed)
    dir_segment_deg: 10.0                 # take the nearest segment only within this angle of u
    dir_surfaces: true                    # eq. 18 also on surface normals (Atlanta directions)
    structural_visible_only: true         # shape/direction losses over the view's Gaussians only
    densify_interval: 100                 # iterations between clone/split/prune/merge
    densify_start: 50                     # first iteration with density control
    densify_until: 0                      # last iteration with density control/conversion (0: none)
    densify_grad_threshold: 0.0005        # mean view-space gradient (NDC units) to densify
    percent_dense: 0.01                   # size threshold clone vs split, times scene extent
    prune_opacity: 0.005                  # prune Gaussians with opacity below this
    prune_scale: 0.5                      # prune Gaussians larger than this times scene extent
    max_gaussians: 200000                 # hard cap on the number of Gaussians
    filter_3d: 0.0                        # 3D low-pass filter variance, training px^2 (0: off)
    dilation_2d: 0.3                      # rasteriser's 2D dilation, px^2 (3DGS 0.3; 0.1 with filter_3d)
    lr_means: 0.0005                      # means learning rate, times the scene extent
    lr_quats: 0.001                       # rotation quaternions
    lr_scales: 0.02                       # log-scales
    lr_opacity: 0.05                      # opacity logits
    lr_sh_dc: 0.0025                      # SH DC colour
    lr_sh_rest: 0.000125                  # higher SH bands
    train_scale: 1.0                      # image scale of the finest training level
    pyramid_levels: 3                     # levels, each half the size of the one above
    pyramid_warmup: 2                     # iterations per coarse level before the next finer
    pyramid_fine_share: 0.25              # after the warm-up, share of finest-level iterations
    init_scale: 0.5                       # image scale the depth seeds are drawn at
    keyframe_budget_s: 1.0                # training seconds (the trainer's CPU) owed per keyframe
    max_lag_keyframes: 8.0                # the mapper is never further behind than this
    refit_move_m: 0.005                   # a correction moving a keyframe more than this
    refit_move_deg: 0.5                   # (or this) re-owes its keyframe budget
    window_size: 5                        # recent keyframes sampled for training
    n_random_old: 2                       # random older keyframes added to the window
    iterations_per_keyframe: 50           # iterations per new keyframe if keyframe_budget_s = 0
    sh_degree: 0                          # spherical harmonics degree (0 on CPU)
    init_stride: 4                        # pixel stride of depth-densified initialisation
    init_alpha: 0.5                       # densify where the current map's alpha is below this
    init_discs: true                      # MMGE only: seeds on planar depth start as flat discs
    init_flatness: 0.1                    # normal / in-plane scale of those discs
    init_lines: false                     # MMGE only: thin line seeds along the keyframe's 3D lines
    init_line_thin: 0.5                   # their thin scales, times the pixel footprint
    register_color: true                  # estimate colour<->depth registration (registration.py)
    register_keyframes: 5                 # estimated over this many first keyframes
    depth_edge_rel: 0.05                  # depth loss skips pixels by a relative jump above this
    exposure: true                        # per-keyframe affine exposure (gain, bias per channel)
    lr_exposure: 0.01                     # its learning rate
    background: 0.0                       # background grey level in [0, 1]
    device: 'auto'                        # 'auto' | 'cpu' | 'cuda'
    backend: 'auto'                       # rasteriser backend 'auto' | 'torch' | 'cpp' | 'gsplat'
    seed: 0                               # random seed of sampling and initialisation
