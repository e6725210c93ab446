# MMD-SLAM's mapping rules as the paper states them (§III-B2, eq. 18), where the package
# defaults differ. Only these fields are set; every other MapperConfig field keeps its
# package default. Use: `mmdslam bench mapping --presets paper`, or pass the file as a
# mapper parameter file (`mmdslam run SRC --out DIR --mapper-params <this file>`).
mapper:
  ros__parameters:
    # The shape loss at the paper's weight lambda_shape = 0.2 (package: 0, see
    # mapping/config.py for the measurements).
    lambda_shape: 0.2
    # Eq. 19's colour term is L1 alone (package: 0.8 L1 + 0.2 D-SSIM, as 3DGS).
    lambda_ssim: 0.0
    # "we reclassify all Weak Gaussians every 1000 iterations" (package: 100).
    conversion_interval: 1000
    # Promotion at TSS = n and nothing else: no point-roundness, pair-ratio or
    # renders-since-last-classification gates (package: 1.5 / 1.5 / 10).
    point_ratio: .inf
    pair_ratio: .inf
    tss_min_seen: 0
    # Eq. 18 on every Gaussian with a dominant direction: Weak ones too, whatever the
    # angle to its nearest segment or Atlanta direction (package: Stable only, 10 / 5 deg).
    dir_stable_only: false
    dir_segment_deg: 90.0
    atlanta_snap_deg: 90.0
    # Eq. 18 sums over the line Gaussians only (package: surface normals too).
    dir_surfaces: false
    # Eqs. 17-18 average over every line / surface Gaussian (K) and every line Gaussian
    # (H), not only those the training view sees (package: the view's only).
    structural_visible_only: false
    # One initialisation in every ablation row: Weak spheres at the seeds, as 3DGS
    # (package: flat discs on planar depth in the Multi-Meta rows only).
    init_discs: false
    init_lines: false
