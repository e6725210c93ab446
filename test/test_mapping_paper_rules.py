"""The mapping rules as the paper gives them (§III-B2 and eqs. 13, 17-19), and the paper preset.

Each test here failed once on the bug it guards: the shape and direction weights of eq. 19
swapped (in `total_loss` or where the mapper calls it), phi dropped from the eq. 13 split
(children's offset or scale), and a paper preset that leaves out a rule the paper states.
"""
import dataclasses
import math
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence
from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.mapping.evolution import align_axis_quats, strategy_from_config
from mmdslam_ros.mapping.gaussians import LINE, POINT, STABLE, SURFACE, WEAK, GaussianModel
from mmdslam_ros.mapping.losses import total_loss
from mmdslam_ros.mapping.mapper import Mapper
from mmdslam_ros.mapping.presets import load_preset, preset_path

PAPER_FILE = Path(__file__).resolve().parents[1] / 'config' / 'presets' / 'paper.yaml'
LRS = {'means': 1e-2, 'quats': 1e-2, 'log_scales': 1e-2, 'opacity_logits': 1e-2,
       'sh_dc': 1e-2, 'sh_rest': 1e-3}


@pytest.fixture(scope='module')
def seq():
    torch.set_num_threads(1)
    return SyntheticSequence(SyntheticConfig(scene='atlanta_room', width=64, height=48,
                                             n_frames=1, seed=0))


@pytest.fixture(scope='module')
def paper():
    assert preset_path('paper').resolve() == PAPER_FILE
    return load_preset(str(PAPER_FILE))


def first_keyframe(seq):
    f = seq[0]
    return Keyframe(0, f.stamp, f.color, f.depth, f.camera, f.gt_pose,
                    lines_w=seq.line_segments_world())


# ----- eq. 19 -------------------------------------------------------------------------
def test_total_loss_weights_each_term_by_its_own_lambda():
    terms = [torch.tensor(v, requires_grad=True) for v in (1.0, 2.0, 3.0, 5.0)]
    loss = total_loss(*terms, lambda_depth=0.1, lambda_shape=0.3, lambda_dir=0.7)
    # Swapped shape / direction weights would give 1 + 0.2 + 2.1 + 1.0 = 4.3.
    assert float(loss.detach()) == pytest.approx(1 + 0.2 + 0.9 + 3.5)
    loss.backward()
    assert [float(t.grad) for t in terms] == pytest.approx([1.0, 0.1, 0.3, 0.7])


def test_mapper_step_weights_shape_and_direction_terms_by_their_lambdas(seq):
    # Distinct weights and both terms non-zero, so a swap where the mapper calls
    # total_loss shows in the loss it logs.
    cfg = MapperConfig(train_scale=1.0, init_stride=4, lambda_depth=0.1, lambda_shape=0.3,
                       lambda_dir=0.7, dir_stable_only=False, atlanta_snap_deg=90.0,
                       dir_segment_deg=90.0, seed=0)
    mapper = Mapper(cfg, device='cpu')
    mapper.add_keyframe(first_keyframe(seq))
    out = mapper.train(1)
    assert out['l_shape'] > 0.01 and out['l_dir'] > 0, out
    want = out['l_rgb'] + 0.1 * out['l_depth'] + 0.3 * out['l_shape'] + 0.7 * out['l_dir']
    assert out['loss'] == pytest.approx(want, rel=1e-5)


def test_mapper_step_blends_dssim_into_the_colour_term_by_lambda_ssim(seq):
    # The first step renders the same initial map in all three mappers, so the logged
    # colour term is L1 at 0, D-SSIM at 1 and their mean at 0.5.
    outs = {}
    for lam in (0.0, 0.5, 1.0):
        mapper = Mapper(MapperConfig(train_scale=1.0, init_stride=4, lambda_ssim=lam, seed=0),
                        device='cpu')
        mapper.add_keyframe(first_keyframe(seq))
        outs[lam] = mapper.train(1)['l_rgb']
    assert outs[1.0] > 0 and abs(outs[1.0] - outs[0.0]) > 1e-3, outs
    assert outs[0.5] == pytest.approx(0.5 * (outs[0.0] + outs[1.0]), rel=1e-5)


# ----- eq. 13 -------------------------------------------------------------------------
def _stable(means, scales, quats, gtype):
    m = GaussianModel()
    m.append(GaussianModel.new_rows(torch.as_tensor(means, dtype=torch.float32),
                                    torch.as_tensor(scales, dtype=torch.float32),
                                    torch.full((len(means), 3), 0.5), 0.5, quats))
    m.create_optimizer(LRS)
    m.types[:] = gtype
    m.promote(torch.arange(len(means)))
    return m


@pytest.mark.parametrize('phi', [0.5, 2.0])
def test_line_split_offsets_and_scales_children_by_phi(phi):
    # phi = 1 (the default) cannot tell phi from no phi: mu -+ u / 2 and s_dir / 2 either way.
    u = torch.tensor([[2.0, -1.0, 0.5]]) / math.sqrt(5.25)
    mu = torch.tensor([[0.3, -0.2, 1.0]])
    m = _stable(mu, [[0.4, 0.02, 0.02]], align_axis_quats(u), LINE)
    strat = strategy_from_config(MapperConfig(split_phi=phi))   # the config reaches the split
    state = strat.initialize_state(1.0)
    strat.clone_and_split(m, state, avg=torch.tensor([1.0]))
    assert len(m) == 2 and m.states.tolist() == [WEAK, WEAK]
    half = 0.5 * phi * 0.4 * u                    # eq. 13 with u the dominant semi-axis
    assert torch.allclose(m.means.detach(), torch.cat([mu - half, mu + half]), atol=1e-5)
    s = m.effective_scales().detach()
    assert torch.allclose(s, torch.tensor([[0.4 / (1 + phi), 0.02, 0.02]] * 2), atol=1e-6)


@pytest.mark.parametrize('phi', [0.5, 2.0])
def test_surface_split_offsets_and_scales_children_by_phi(phi):
    m = _stable(torch.zeros(1, 3), [[0.01, 0.3, 0.3]],
                align_axis_quats(torch.tensor([[0.0, 0.0, 1.0]])), SURFACE)
    strat = strategy_from_config(MapperConfig(split_phi=phi))
    state = strat.initialize_state(1.0)
    strat.clone_and_split(m, state, avg=torch.tensor([1.0]))
    assert len(m) == 3 and m.types.tolist() == [SURFACE] * 3
    p = m.means.detach()
    # mu + phi v_i with |v_i| = a / 2: a triangle of circumradius phi a / 2 in the plane.
    assert torch.allclose(p.norm(dim=1), torch.full((3,), phi * 0.15), atol=1e-5)
    assert torch.allclose(p[:, 2], torch.zeros(3), atol=1e-6)
    s = m.effective_scales().detach()
    a = 0.3 / (1 + phi)
    assert torch.allclose(s, torch.tensor([[0.01, a, a]] * 3), atol=1e-6)


# ----- the paper preset -----------------------------------------------------------------
def test_paper_preset_has_the_papers_loss_weights(paper):
    # §IV-A, implementation details: lambda_depth = 0.1, lambda_shape = 0.2, lambda_dir = 0.2.
    assert (paper.lambda_depth, paper.lambda_shape, paper.lambda_dir) == (0.1, 0.2, 0.2)
    assert paper.lambda_ssim == 0.0           # eq. 19's colour term is L1 alone
    assert paper.use_multimeta and paper.use_structural_losses


def test_paper_preset_reclassifies_every_1000_iterations(paper):
    # §III-B2: "we reclassify all Weak Gaussians every 1000 iterations"; TSS = n promotes.
    strat = strategy_from_config(paper)
    state = strat.initialize_state(1.0)
    m = GaussianModel()
    m.append(GaussianModel.new_rows(torch.rand(4, 3), torch.full((4, 3), 0.01),
                                    torch.full((4, 3), 0.5), 0.5))
    m.create_optimizer(LRS)
    info = SimpleNamespace(means2d=torch.zeros(4, 2), alpha=torch.zeros(8, 8),
                           radii=torch.ones(4, dtype=torch.int32))
    changed, tss = [], m.tss.clone()
    for step in range(1, 2001):
        strat.step_post_backward(m, info, state, step)
        if not torch.equal(m.tss, tss):
            changed.append(step)
            tss = m.tss.clone()
    assert changed == [1000, 2000]
    assert m.types.tolist() == [POINT] * 4 and m.states.tolist() == [STABLE] * 4  # TSS = n


def _out_of_view(mapper, kf, scales, types, quats=None):
    """Append Weak Gaussians 3 m behind the keyframe's camera: no training view sees them."""
    behind = torch.as_tensor(kf.T_wc[:3, 3] - 3.0 * kf.T_wc[:3, 2], dtype=torch.float32)
    k = len(types)
    mapper.model.append(GaussianModel.new_rows(
        behind[None].repeat(k, 1) + 0.2 * torch.arange(k)[:, None], torch.tensor(scales),
        torch.full((k, 3), 0.5), quats=quats, types=torch.tensor(types)))
    return torch.arange(len(mapper.model) - k, len(mapper.model))


def _paper_mapper(paper, seq, **changes):
    cfg = dataclasses.replace(paper, train_scale=1.0, init_stride=4, densify_start=10_000,
                              **changes)
    mapper = Mapper(cfg, device='cpu')
    kf = first_keyframe(seq)
    mapper.add_keyframe(kf)
    mapper.apply_pending()
    return mapper, kf


def test_paper_preset_puts_the_shape_loss_on_every_line_and_surface(paper, seq):
    # Eq. 17 averages over all K line and surface Gaussians, seen by the view or not.
    mapper, kf = _paper_mapper(paper, seq)
    idx = _out_of_view(mapper, kf, [[0.3, 0.05, 0.01], [0.01, 0.3, 0.1], [0.05, 0.04, 0.03]],
                       [LINE, SURFACE, POINT])
    before = mapper.model.params['log_scales'].detach()[idx].clone()
    out = mapper.train(5)
    assert out['l_shape'] > 0
    moved = (mapper.model.params['log_scales'].detach()[idx] - before).abs().amax(1)
    assert moved[0] > 0.01 and moved[1] > 0.01, moved   # the ribbon line, the oval surface
    assert moved[2] == 0.0, moved                         # no shape term on points


def test_paper_preset_guides_line_gaussians_by_eq18(paper, seq):
    # Eq. 18 sums over the H line Gaussians (Weak ones too); surfaces' normals are our
    # addition (dir_surfaces), off in the paper preset.
    axes = torch.tensor([[math.cos(0.5), math.sin(0.5), 0.0], [0.0, math.sin(0.5),
                                                                math.cos(0.5)]])
    moved = {}
    for surfaces in (False, True):
        mapper, kf = _paper_mapper(paper, seq, **({'dir_surfaces': True} if surfaces else {}))
        assert mapper.lines.atlanta_frame is not None
        idx = _out_of_view(mapper, kf, [[0.3, 0.01, 0.01], [0.01, 0.3, 0.3]], [LINE, SURFACE],
                           quats=align_axis_quats(axes))
        before = mapper.model.params['quats'].detach()[idx].clone()
        out = mapper.train(5)
        assert out['l_dir'] > 0
        moved[surfaces] = (mapper.model.params['quats'].detach()[idx] - before).abs().amax(1)
    assert moved[False][0] > 1e-3 and moved[False][1] == 0.0, moved
    assert moved[True][1] > 1e-3, moved

