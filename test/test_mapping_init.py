"""Gaussian seeding from keyframe depth: depth normals and flat Weak discs (MMGE only)."""
import numpy as np
import torch

from mmdslam_ros.camera import Camera
from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence
from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.mapping import init
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.mapping.gaussians import SURFACE, WEAK
from mmdslam_ros.mapping.mapper import Mapper

CAM = Camera(60.0, 60.0, 31.5, 23.5, 64, 48)


def plane_depth(normal_c: np.ndarray, offset: float) -> np.ndarray:
    """Depth [48, 64] of the plane n . X = offset seen by CAM (camera frame)."""
    us, vs = np.meshgrid(np.arange(64), np.arange(48))
    rays = np.stack([(us - CAM.cx) / CAM.fx, (vs - CAM.cy) / CAM.fy, np.ones_like(us, float)],
                    -1)
    return (offset / (rays @ normal_c)).astype(np.float32)


def test_depth_normals_of_a_tilted_plane_face_the_camera_and_skip_its_crease():
    n_true = np.array([0.3, -0.2, -1.0])
    n_true /= np.linalg.norm(n_true)
    depth = plane_depth(n_true, -2.0)
    normals, planar = init.depth_normal_map(depth, CAM, step=2)
    assert planar[2:-2, 2:-2].all() and not planar[:2].any()    # border has no neighbours
    assert np.allclose(normals[planar], n_true, atol=1e-4)
    # A room corner (two walls meeting at 90 degrees at the image centre column), a depth
    # step and a hole are not planar; the walls away from them are.
    a, b = np.array([1.0, 0, -1]) / np.sqrt(2), np.array([-1.0, 0, -1]) / np.sqrt(2)
    corner = np.maximum(plane_depth(a, -2.0), plane_depth(b, -2.0))
    corner[:, 50:] *= 0.8
    corner[10, 10] = 0
    _, planar = init.depth_normal_map(corner, CAM, step=2)
    assert not planar[:, 31:33].any() and not planar[:, 49:51].any()
    assert not planar[10, 8:13:2].any() and not planar[8:13:2, 10].any()
    assert planar[2:-2, 2:29].mean() > 0.95 and planar[2:-2, 35:47].all()


def test_seed_normals_are_rotated_to_the_world_and_invalid_off_image():
    T = np.eye(4)
    T[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    T[:3, 3] = [1.0, 2.0, 0.5]
    depth = plane_depth(np.array([0, 0, -1.0]), -2.0)
    normals, planar = init.depth_normal_map(depth, CAM, step=2)
    pc = CAM.backproject(np.array([[30.0, 20.0], [1000.0, 20.0]]), np.array([2.0, 2.0]))
    pw = pc @ T[:3, :3].T + T[:3, 3]
    n_w, ok = init.seed_normals(pw, normals, planar, CAM, T)
    assert ok.tolist() == [True, False]
    assert np.allclose(n_w[0], T[:3, :3] @ [0, 0, -1.0], atol=1e-5)
    s = init.flat_disc_scales(np.array([0.1, 0.2]), ok, 0.1)
    assert np.allclose(s, [[0.01, 0.1, 0.1], [0.2, 0.2, 0.2]])


def test_normals_at_seed_pixels_equal_the_whole_map():
    # Seeding computes normals at its seeds' pixels only: the same values as the map there,
    # borders, the crease, the depth step and the hole included.
    a, b = np.array([1.0, 0, -1]) / np.sqrt(2), np.array([-1.0, 0, -1]) / np.sqrt(2)
    depth = np.maximum(plane_depth(a, -2.0), plane_depth(b, -2.0))
    depth[:, 50:] *= 0.8
    depth[10, 10] = 0
    depth[16:28, 16:28] = np.nan   # a hole of NaN: no normals inside it either
    for step in (1, 2, 3):
        normals, planar = init.depth_normal_map(depth, CAM, step=step)
        vs, us = np.mgrid[0:48, 0:64]
        n_at, ok_at = init.depth_normals_at(depth, CAM, us.ravel(), vs.ravel(), step=step)
        assert np.array_equal(ok_at, planar.ravel())
        assert np.array_equal(n_at, normals.reshape(-1, 3))
    T = np.eye(4)
    T[:3, 3] = [0.2, -0.1, 0.3]
    rng = np.random.default_rng(0)
    uv = rng.uniform(-5, 70, (300, 2))
    pw = CAM.backproject(uv, rng.uniform(0.5, 3.0, 300)) + T[:3, 3]
    got = init.seed_normals_from_depth(pw, depth, CAM, T, step=2)
    want = init.seed_normals(pw, *init.depth_normal_map(depth, CAM, step=2), CAM, T)
    assert got[1].any() and not got[1].all()
    assert np.array_equal(got[1], want[1]) and np.array_equal(got[0], want[0])


def test_mmge_seeds_planar_depth_as_weak_surface_discs_and_3dgs_as_spheres():
    torch.set_num_threads(1)
    seq = SyntheticSequence(SyntheticConfig(scene='atlanta_room', width=64, height=48,
                                            n_frames=2, seed=0))
    f = seq[0]
    kf = Keyframe(0, f.stamp, f.color, f.depth, f.camera, f.gt_pose)
    normals_c, planar = init.depth_normal_map(f.depth, f.camera, step=1)
    for mmge in (True, False):
        # Seeds from the full-resolution depth, unmasked, as the normals above are.
        mapper = Mapper(MapperConfig(train_scale=1.0, init_scale=1.0, init_stride=2,
                                     depth_edge_rel=0.0, use_multimeta=mmge), device='cpu')
        mapper.add_keyframe(kf)
        mapper.apply_pending()
        m = mapper.model
        s = m.effective_scales().detach()
        ratio = s.max(1).values / s.min(1).values
        assert bool((m.states == WEAK).all())
        if not mmge:
            assert torch.allclose(ratio, torch.ones_like(ratio))
            continue
        disc = m.types == SURFACE
        n_w, ok = init.seed_normals(m.means.detach().numpy(), normals_c, planar, f.camera,
                                    f.gt_pose)
        # Every seed on a planar pixel is a disc, and only those.
        assert disc.numpy().tolist() == ok.tolist() and ok.mean() > 0.7
        assert torch.allclose(ratio[disc], torch.full_like(ratio[disc], 10.0), rtol=1e-4)
        thin = m.dominant_axes().detach()[disc].numpy()
        assert np.all(np.abs((thin * n_w[ok]).sum(1)) > 0.999)


def test_line_seeds_follow_visible_uncovered_segments_and_skip_occluded_parts():
    # A fronto-parallel wall at z = 2 m; a horizontal segment on it, one behind it
    # (occluded) and one behind the camera.
    depth = plane_depth(np.array([0, 0, -1.0]), -2.0)
    color = np.full((48, 64, 3), 0.25, np.float32)
    color[20, :] = 0.9
    y = (20 - CAM.cy) / CAM.fy * 2.0
    on_wall = [[-0.5, y, 2.0], [0.5, y, 2.0]]
    behind = [[-0.5, 0.3, 3.0], [0.5, 0.3, 3.0]]
    back = [[-0.5, 0.0, -1.0], [0.5, 0.0, -1.0]]
    segs = np.array([on_wall, behind, back])
    seed = init.line_seeds(segs, color, depth, CAM, np.eye(4), stride=2)
    n = seed['means'].shape[0]
    assert n >= 14                                   # 1 m at 2 m is 30 px: every 2 px
    assert np.allclose(seed['means'][:, 1], y) and np.allclose(seed['means'][:, 2], 2.0)
    assert np.allclose(np.abs(seed['dirs'][:, 0]), 1.0)
    assert np.allclose(seed['colors'], 0.9)          # coloured from the stripe's pixels
    foot = 2.0 / 60.0
    assert np.allclose(seed['scales'][:, 1:], 0.5 * foot)
    assert np.all(seed['scales'][:, 0] > seed['scales'][:, 1])
    # Where the map already covers the view (alpha high on the left half) nothing is added.
    alpha = np.zeros((48, 64), np.float32)
    alpha[:, :32] = 1.0
    half = init.line_seeds(segs, color, depth, CAM, np.eye(4), stride=2, alpha=alpha)
    assert 0 < half['means'].shape[0] < n and np.all(half['means'][:, 0] > -0.05)


def test_mmge_seeds_line_gaussians_along_keyframe_lines_and_3dgs_does_not():
    seq = SyntheticSequence(SyntheticConfig(scene='atlanta_room', width=64, height=48,
                                            n_frames=2, seed=0))
    f = seq[0]
    lines = seq.line_segments_world(include_painted=True)
    kf = Keyframe(0, f.stamp, f.color, f.depth, f.camera, f.gt_pose,
                  line_ids=np.arange(len(lines)), lines_w=lines)
    counts = {}
    for mmge, with_lines in ((True, True), (True, False), (False, True)):
        mapper = Mapper(MapperConfig(train_scale=1.0, init_stride=2, use_multimeta=mmge,
                                     init_lines=with_lines), device='cpu')
        mapper.add_keyframe(kf)
        mapper.apply_pending()
        counts[(mmge, with_lines)] = (len(mapper.model), int((mapper.model.types == 1).sum()))
    seeded = counts[(True, True)][0] - counts[(True, False)][0]
    assert seeded > 20
    assert counts[(True, True)][1] >= seeded            # every line seed is line-typed
    assert counts[(False, True)][1] == 0               # plain 3DGS: no typed seeds
