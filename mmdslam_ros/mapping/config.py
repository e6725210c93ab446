"""Mapper configuration (paper §III-B, Table III ablation switches MMGE and SSO).

One frozen dataclass of scalar fields, the single source of truth for the mapper node's
ROS parameters and `config/mapper.yaml`.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MapperConfig:
    """Hyper-parameters of the Multi-Meta Gaussian mapper."""

    # --- ablation switches (Table III) ---
    use_multimeta: bool = True           # MMGE: typed Gaussians, TSS conversion, typed split/merge
    use_structural_losses: bool = True   # SSO: shape (eqs. 16-17) and direction (eq. 18) losses
    # --- loss weights (eq. 19) ---
    lambda_depth: float = 0.1            # weight of the L1 depth loss
    # L_rgb = (1 - l) L1 + l (1 - SSIM), as 3DGS trains (l = 0.2); the paper's eq. 19 has
    # L1 alone (config/presets/paper.yaml sets 0).
    lambda_ssim: float = 0.2             # weight of D-SSIM inside the colour loss
    # The paper's 0.2 (config/presets/paper.yaml keeps it) costs held-out PSNR at our
    # iteration counts: +MMGE+SSO row, 2100 its, lambda_shape 0.2 -> 0 (one run each):
    # dev atlanta_room@0 / office_boxes@0 33.06 -> 33.76 / 33.84 -> 34.39 (0.02: 33.49 /
    # 34.06; 0.05: 33.27 / 34.24); test atlanta_room@11 / office_boxes@12 / lowtex_lines@13
    # +noise 32.45 -> 32.59 / 33.24 -> 33.72 / 34.95 -> 34.55, Replica room0 33.30 -> 33.63;
    # the demo's stream at its ~300 its 28.23 -> 28.69 dB; test_mapping_mapper's 64x48
    # scene, 600 its, mapper seed 2: 27.70 -> 30.78. At 0 the term is skipped (l_shape
    # logs 0); set a weight to use it.
    lambda_shape: float = 0.0            # weight of the shape loss (eqs. 16-17)
    lambda_dir: float = 0.2              # weight of the direction loss
    # --- Multi-Meta evolution (§III-B2) ---
    # The paper reclassifies every 1000 its in runs of ~30k its; our CPU runs are 300 to a
    # few thousand its, so every 100 its with n = 2 promotes from 200 its on and leaves
    # several reclassifications per run (with 1000 / 3 nothing would be promoted at all).
    conversion_interval: int = 100       # iterations between TSS reclassifications
    tss_n: int = 2                       # promote Weak -> Stable when TSS reaches this
    line_ratio: float = 3.0              # line when s_max / s_mid exceeds this
    surface_ratio: float = 3.0           # surface when s_mid / s_min exceeds this (and not line)
    point_ratio: float = 1.5             # promote a point only if s_max / s_min is below this
    tss_min_seen: int = 10               # training renders since last classification to count
    # Promote only what already has the Stable shape (eqs. 11-12: round line cross-section,
    # round surface disc), so promotion does not visibly change it. `mmdslam bench mapping
    # --iterations 800 --seeds 0 1 2 3`: +MMGE 34.83 / 33.46 dB held-out PSNR (atlanta_room
    # / office_boxes) vs 34.76 / 33.06 with `--set pair_ratio=1000` (no such test).
    pair_ratio: float = 1.5              # promote if line s_mid/s_min (surf. s_max/s_mid) < this
    split_phi: float = 1.0               # eq. 13 scaling factor phi of typed splits
    merge_distance: float = 0.02         # metres: neighbourhood (voxel) size for merging
    merge_scale: float = 0.01            # metres: only Stable ones with dominant scale below merge
    max_merges: int = 2000               # bound on merges per densification step (CPU cost)
    dir_radius: float = 0.05             # metres: nearest 3D segment search radius (eq. 18)
    # Guide only what is nearly aligned already (5 / 10 degrees): +0.4 dB held-out PSNR
    # over 10 / 30 on atlanta_room at 1200 its (2 seeds); looser gates also catch texture
    # lines that end near a structural edge or run a few degrees off a dominant direction.
    atlanta_snap_deg: float = 5.0        # guide to an Atlanta direction only within this angle
    dir_stable_only: bool = True         # direction loss on Stable lines/surfaces only (typed)
    dir_segment_deg: float = 10.0        # take the nearest segment only within this angle of u
    # Our addition to eq. 18, which guides line Gaussians only: surface normals are guided
    # to the Atlanta directions too (the paper preset turns it off).
    dir_surfaces: bool = True            # eq. 18 also on surface normals (Atlanta directions)
    structural_visible_only: bool = True  # shape/direction losses over the view's Gaussians only
    # --- density control (3DGS) ---
    densify_interval: int = 100          # iterations between clone/split/prune/merge
    densify_start: int = 50              # first iteration with density control
    densify_until: int = 0               # last iteration with density control/conversion (0: none)
    # 3DGS uses 2e-4 at 800x800 for 30k its; at our 160x120 training images 2e-4 splits
    # far more (4.5k vs 2.5k Gaussians) for no held-out gain, so 5e-4.
    densify_grad_threshold: float = 0.0005  # mean view-space gradient (NDC units) to densify
    percent_dense: float = 0.01          # size threshold clone vs split, times scene extent
    prune_opacity: float = 0.005         # prune Gaussians with opacity below this
    prune_scale: float = 0.5             # prune Gaussians larger than this times scene extent
    max_gaussians: int = 200000          # hard cap on the number of Gaussians
    # 3D low-pass filter (mapping/filter3d.py, Mip-Splatting's 3D smoothing filter): every
    # scale is drawn as sqrt(s^2 + v (z/f)^2), z/f one finest-level training pixel at the
    # closest keyframe, v this variance in pixels^2 (Mip-Splatting: 0.2); 0 turns it off.
    filter_3d: float = 0.0
    # The rasteriser's screen-space dilation, px^2 added to every projected 2D covariance:
    # 3DGS's 0.3. Beside filter_3d, Mip-Splatting lowers it to 0.1 (its 2D filter) so that
    # the two together blur a training view about as much as 0.3 alone.
    dilation_2d: float = 0.3
    # --- optimiser learning rates (Adam) ---
    # 3DGS uses 1.6e-4 for 30k its; our few-hundred-iteration runs need larger steps
    # (+0.5 dB held-out PSNR measured at 600 its).
    # A live CPU run trains each keyframe only ~5-10 times, and seeds start as large as
    # their grid spacing: log-scales need 4x 3DGS's step to shrink onto detail in that
    # many its. Held-out PSNR at the tracked pose with lr_scales 0.005 -> 0.02 (the
    # tracker's stream as bench mapping builds it, trained by its train_on_stream, scored
    # by render_eval.score_views, seed 0): 7-Scenes piece, 364 its: 19.38 -> 19.71 dB
    # (18.85 -> 19.22 without the exposure prediction); demo stream, 312 its: 26.54 -> 27.48;
    # Replica piece, 300 its: 27.82 -> 28.87 (with lr_sh_dc 0.005); test_mapping_mapper's
    # 64x48 scene, 300 its: 26.23 -> 26.44. (lr_sh_dc 0.005 as well: about as good on
    # 7-Scenes and the demo, but 23.67 on that small scene.)
    lr_means: float = 0.0005             # means learning rate, times the scene extent
    lr_quats: float = 0.001              # rotation quaternions
    lr_scales: float = 0.02              # log-scales
    lr_opacity: float = 0.05             # opacity logits
    lr_sh_dc: float = 0.0025             # SH DC colour
    lr_sh_rest: float = 0.000125         # higher SH bands
    # --- training schedule (mapping/schedule.py) ---
    # Finest pyramid level: full input resolution; most iterations run a level or two
    # below it (see pyramid_*), so sensor resolution costs little on the CPU.
    train_scale: float = 1.0             # image scale of the finest training level
    pyramid_levels: int = 3              # levels, each half the size of the one above
    pyramid_warmup: int = 2              # iterations per coarse level before the next finer
    pyramid_fine_share: float = 0.25     # after the warm-up, share of finest-level iterations
    init_scale: float = 0.5              # image scale the depth seeds are drawn at
    # Wall-clock training per keyframe (0: iterations_per_keyframe counts instead);
    # owed time is capped at max_lag_keyframes keyframes, so the tail is bounded.
    # 8 keyframes: a tail of at most 8 s. With lambda_shape 0, `mmdslam demo` (3 runs) at
    # 8 / 4: 29.26 / 28.87 / 29.47 dB at 10.1-10.7 FPS against 28.31 / 27.90 / 28.58 dB at
    # 12.7-13.6 FPS; `mmdslam run` on the 7-Scenes piece: 19.73 / 19.67 dB in 70 / 82 s
    # against 19.70 / 18.70 dB in 65 / 72 s (lambda_shape 0.05 with 8: demo 27.99 / 29.17 /
    # 28.94 / 28.15 dB, 7-Scenes 20.38 / 19.76 / 19.66 / 19.92 dB).
    keyframe_budget_s: float = 1.0       # training seconds (the trainer's CPU) owed per keyframe
    max_lag_keyframes: float = 8.0       # the mapper is never further behind than this
    refit_move_m: float = 0.005          # a correction moving a keyframe more than this
    refit_move_deg: float = 0.5          # (or this) re-owes its keyframe budget
    window_size: int = 5                 # recent keyframes sampled for training
    n_random_old: int = 2                # random older keyframes added to the window
    iterations_per_keyframe: int = 50    # iterations per new keyframe if keyframe_budget_s = 0
    sh_degree: int = 0                   # spherical harmonics degree (0 on CPU)
    init_stride: int = 4                 # pixel stride of depth-densified initialisation
    init_alpha: float = 0.5              # densify where the current map's alpha is below this
    # Flat Weak discs on planar depth (MMGE only; plain 3DGS keeps its spheres). +MMGE at
    # 1200 its, 2 seeds: +1.0 / +1.25 dB held-out PSNR (atlanta_room / office_boxes) scored
    # right after the last density step, +0.3 dB (atlanta_room) after a 100-it refinement.
    init_discs: bool = True              # MMGE only: seeds on planar depth start as flat discs
    init_flatness: float = 0.1           # normal / in-plane scale of those discs
    # Our addition to §III-B2's seeding at tracked 3D points, off by default: the tracker's
    # 3D line segments seed thin Weak line Gaussians too. `mmdslam bench mapping --seeds 0
    # 1 2 3` (3000 its): it lifts +MMGE (39.10 / 38.94 dB atlanta_room / office_boxes vs
    # 38.84 / 38.19) but lowers the full method (38.89 / 38.40 vs 39.03 / 38.76).
    init_lines: bool = False             # MMGE only: thin line seeds along the keyframe's 3D lines
    init_line_thin: float = 0.5          # their thin scales, times the pixel footprint
    # --- real sensors ---
    register_color: bool = True          # estimate colour<->depth registration (registration.py)
    register_keyframes: int = 5          # estimated over this many first keyframes
    depth_edge_rel: float = 0.05         # depth loss skips pixels by a relative jump above this
    exposure: bool = True                # per-keyframe affine exposure (gain, bias per channel)
    lr_exposure: float = 0.01            # its learning rate
    background: float = 0.0              # background grey level in [0, 1]
    device: str = 'auto'                 # 'auto' | 'cpu' | 'cuda'
    backend: str = 'auto'                # rasteriser backend 'auto' | 'torch' | 'cpp' | 'gsplat'
    seed: int = 0                        # random seed of sampling and initialisation
