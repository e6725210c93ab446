"""3D low-pass filter (mapping/filter3d.py): footprints, rendered scales, rows, PLY, mapper."""
import cv2
import numpy as np
import pytest
import torch

from mmdslam_ros.camera import Camera
from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence
from mmdslam_ros.evaluation.type_coverage import type_weights
from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.mapping import filter3d, training
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.mapping.evolution import clone_rows
from mmdslam_ros.mapping.gaussians import LINE, SURFACE, GaussianModel
from mmdslam_ros.mapping.mapper import Mapper
from mmdslam_ros.mapping.ply import load_ply, save_ply
from mmdslam_ros.mapping.rasterizer import render
from mmdslam_ros.mapping.views import TrainView

CAM = Camera(100.0, 100.0, 49.5, 39.5, 100, 80)


def view_at(z_offset, camera=CAM, vid=0):
    T = np.eye(4)
    T[2, 3] = z_offset
    return TrainView(vid, camera, T, None, None)


def draw(m, camera, scales=None):
    s = m.render_scales() if scales is None else scales
    return render(m.means, m.params['quats'], s, m.opacities(), m.render_colors(), camera,
                  np.eye(4), backend='torch')


def test_footprint_is_one_pixel_at_the_closest_view_that_sees_it():
    means = torch.tensor([[0.0, 0.0, 2.0],     # 2 m from view 0, 3 m from view 1
                          [0.1, 0.0, 4.0],     # 4 / 5 m
                          [0.0, 0.0, -5.0],    # behind both
                          [5.0, 0.0, 1.0]])    # beside both, outside the images
    fp = filter3d.pixel_footprints(means, [view_at(0.0), view_at(-1.0, vid=1)])
    assert torch.allclose(fp[:2], torch.tensor([2.0, 4.0]) / CAM.fx)
    # Seen by no view: the largest footprint of the seen ones, as Mip-Splatting.
    assert torch.allclose(fp[2:], torch.full((2,), 4.0 / CAM.fx))
    assert torch.equal(filter3d.pixel_footprints(means[2:], [view_at(0.0)]), torch.zeros(2))


def thin_lines(n=40):
    """Line Gaussians across the view, far thinner than a pixel (as the shape loss leaves them)."""
    g = torch.Generator().manual_seed(0)
    m = GaussianModel()
    means = torch.rand(n, 3, generator=g) * torch.tensor([1.4, 1.0, 0.0]) \
        + torch.tensor([-0.7, -0.5, 2.0])
    ang = torch.rand(n, generator=g) * np.pi
    q = torch.stack([torch.cos(ang / 2), torch.zeros(n), torch.zeros(n), torch.sin(ang / 2)], 1)
    scales = torch.tensor([0.05, 1e-5, 1e-5]).expand(n, 3)
    m.append(GaussianModel.new_rows(means, scales, torch.rand(n, 3, generator=g), 0.9, q,
                                    types=torch.full((n,), LINE)))
    return m


def test_filtered_scales_and_renders_keep_what_training_saw_at_a_finer_resolution():
    m = thin_lines()
    train_cam, fine_cam = CAM, CAM.resized(800, 640)
    s = m.effective_scales().detach()
    assert torch.equal(m.render_scales(), s)           # no filter: the scales as they are
    filter3d.refresh(m, [view_at(0.0)], 0.2)
    fp = 2.0 / CAM.fx
    assert torch.allclose(m.filter_var, torch.full((len(m),), 0.2 * fp * fp))
    assert torch.allclose(m.render_scales(), torch.sqrt(s * s + 0.2 * fp * fp))

    def fine_and_train(scales):
        with torch.no_grad():
            coarse = draw(m, train_cam, scales).color.numpy()
            fine = draw(m, fine_cam, scales).color.numpy()
        down = cv2.resize(fine, (train_cam.width, train_cam.height),
                          interpolation=cv2.INTER_AREA)
        return float(np.abs(down - coarse).mean()), float(down.mean() / coarse.mean())

    err_raw, ink_raw = fine_and_train(s)
    err_filtered, ink_filtered = fine_and_train(None)
    # Unfiltered, lines far thinner than a pixel keep about an eighth of their ink in a
    # render 8x finer (only the rasteriser's 0.3 px dilation widens them, and it shrinks
    # with the pixel); filtered, they stay at least 0.45 training pixels wide: about
    # sqrt(0.2 / (0.2 + 0.3)) of the ink the training saw.
    assert ink_raw < 0.2 and ink_filtered > 0.55, (ink_raw, ink_filtered)
    assert err_filtered < 0.6 * err_raw, (err_raw, err_filtered)


def test_filter_rows_follow_edits_and_children():
    m = thin_lines(10)
    m.filter_var = torch.arange(10, dtype=torch.float32)
    kids = clone_rows(m, torch.tensor([3, 7]))
    assert torch.equal(kids['filter_var'], torch.tensor([3.0, 7.0]))
    m.append(kids)
    keep = torch.ones(12, dtype=torch.bool)
    keep[[0, 5]] = False
    m.keep(keep)
    assert torch.equal(m.filter_var, torch.tensor([1, 2, 3, 4, 6, 7, 8, 9, 3, 7.0]))
    fresh = GaussianModel.new_rows(torch.zeros(2, 3), torch.full((2,), 0.01), torch.ones(2, 3))
    assert torch.equal(fresh['filter_var'], torch.zeros(2))


def test_saved_map_has_the_filter_baked_in_for_any_viewer(tmp_path):
    m = thin_lines(60)
    m.types[20:40] = SURFACE
    m.promote(torch.arange(0, 60, 2))            # Stable lines, surfaces and their ratios
    filter3d.refresh(m, [view_at(0.0)], 0.5)
    back = load_ply(save_ply(m, tmp_path / 'map.ply'))
    assert torch.equal(back.filter_var, torch.zeros(len(m)))
    assert torch.allclose(back.render_scales(), m.render_scales().detach(), rtol=1e-5)
    with torch.no_grad():
        a, b = draw(m, CAM), draw(back, CAM)
    assert a.alpha.max() > 0.5
    assert torch.allclose(a.color, b.color, atol=1e-5)


@pytest.fixture(scope='module')
def seq():
    torch.set_num_threads(1)
    return SyntheticSequence(SyntheticConfig(scene='atlanta_room', width=64, height=48,
                                             n_frames=13, seed=0))


def trained(seq, **kw):
    mapper = Mapper(MapperConfig(train_scale=0.5, init_stride=2, **kw), device='cpu')
    for i in (0, 6, 12):
        f = seq[i]
        mapper.add_keyframe(Keyframe(i, f.stamp, f.color, f.depth, f.camera, f.gt_pose))
    mapper.train(30)
    return mapper


def test_mapper_filters_at_its_finest_training_level(seq):
    plain = trained(seq)
    assert torch.equal(plain.model.filter_var, torch.zeros(len(plain.model)))
    mapper = trained(seq, filter_3d=0.2)
    views = list(mapper.views.values())
    assert views[0].camera.width == 32               # the finest level, train_scale 0.5
    fp = filter3d.pixel_footprints(mapper.model.means.detach(), views)
    # Refreshed after the last density step; the means have moved a little since.
    assert torch.allclose(mapper.model.filter_var, 0.2 * fp * fp, rtol=0.1)
    minor = mapper.model.render_scales().detach().min(1).values
    assert bool((minor >= torch.sqrt(mapper.model.filter_var) * (1 - 1e-6)).all())
    # The mapper's renders (training and scoring) draw the filtered scales.
    f = seq[3]
    filtered = mapper.render(f.camera, f.gt_pose)[0].astype(float)
    mapper.model.filter_var.zero_()
    raw = mapper.render(f.camera, f.gt_pose)[0].astype(float)
    assert np.abs(filtered - raw).mean() > 0.5


def test_the_mapper_trains_and_renders_with_its_2d_dilation(seq):
    # Mip-Splatting's pairing: the 3D filter with the 2D dilation lowered to 0.1 px^2.
    mapper = trained(seq, filter_3d=0.2, dilation_2d=0.1)
    f = seq[3]
    m = mapper.model
    cam = mapper.color_camera(f.camera)
    out = training.render_model(m, cam, f.gt_pose, mapper.config)
    with torch.no_grad():
        direct = [render(m.means, m.params['quats'], m.render_scales(), m.opacities(),
                         m.render_colors(), cam, f.gt_pose, backend=mapper.config.backend,
                         background=torch.full((3,), float(mapper.config.background)),
                         low_pass=d).color for d in (0.1, 0.3)]
    assert torch.allclose(out.color.detach(), direct[0])
    assert not torch.allclose(direct[0], direct[1], atol=1e-5)   # and not the 0.3 default
    # The structure-pixel census draws as the mapper does.
    weights = type_weights(m, cam, f.gt_pose, 'torch', mapper.config.dilation_2d)
    assert not np.allclose(weights, type_weights(m, cam, f.gt_pose, 'torch'))
