"""Multi-Meta Gaussian model: eqs. 10-12 scales, free parameters, Adam-consistent edits."""
import math

import pytest
import torch

from mmdslam_ros.mapping.gaussians import (
    LINE,
    POINT,
    STABLE,
    SURFACE,
    WEAK,
    GaussianModel,
    matrix_to_quat,
    quat_to_matrix,
)

LRS = {'means': 1e-2, 'quats': 1e-2, 'log_scales': 1e-2, 'opacity_logits': 1e-2,
       'sh_dc': 1e-2, 'sh_rest': 1e-3}


def random_model(n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    m = GaussianModel(sh_degree=0)
    q = torch.randn(n, 4, generator=g)
    rows = GaussianModel.new_rows(torch.randn(n, 3, generator=g),
                                  torch.rand(n, 3, generator=g) * 0.1 + 0.01,
                                  torch.rand(n, 3, generator=g), 0.5, q / q.norm(dim=1,
                                                                                keepdim=True))
    m.append(rows)
    m.create_optimizer(LRS)
    return m


def test_quaternion_matrix_round_trip():
    q = torch.randn(200, 4, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    q = torch.where(q[:, :1] < 0, -q, q)
    R = quat_to_matrix(q)
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=R.dtype).expand(200, 3, 3),
                          atol=1e-10)
    assert torch.allclose(matrix_to_quat(R), q, atol=1e-9)


def test_effective_scales_follow_eqs_10_to_12():
    m = random_model(4)
    with torch.no_grad():
        m.params['log_scales'][:] = torch.log(torch.tensor(
            [[0.3, 0.05, 0.04], [0.2, 0.01, 0.01], [0.01, 0.2, 0.21], [0.02, 0.03, 0.025]]))
    m.types[:] = torch.tensor([POINT, LINE, SURFACE, POINT])
    m.states[:3] = STABLE
    m.ratio_n[:] = torch.tensor([1.0, 7.0, 5.0, 1.0])
    s = m.effective_scales().detach()
    a, b, c = (math.exp(math.log(x)) for x in (0.3, 0.2, 0.01))
    assert torch.allclose(s[0], torch.tensor([a, a, a]))               # eq. 10 isotropic
    assert torch.allclose(s[1], torch.tensor([b, b / 7, b / 7]))       # eq. 11
    assert torch.allclose(s[2], torch.tensor([c, c * 5, c * 5]))       # eq. 12
    assert torch.allclose(s[3], torch.tensor([0.02, 0.03, 0.025]))     # Weak: all free


def test_stable_rows_expose_fewer_free_parameters_and_get_no_gradient_there():
    m = random_model(5)
    weak_count = m.free_parameter_count()
    per = 3 + 4 + 3 + 1 + 3  # means, quats, scales, opacity, colour
    assert weak_count == 5 * per
    m.types[:] = torch.tensor([POINT, LINE, SURFACE, LINE, SURFACE])
    m.promote(torch.tensor([0, 1, 2]))
    assert m.free_parameter_count() == weak_count - 3 * 2
    loss = (m.effective_scales() ** 2).sum() * 1000
    loss.backward()
    grad = m.params['log_scales'].grad
    assert torch.all(grad[:3, 1:] == 0)
    assert torch.all(grad[:3, 0] != 0) and torch.all(grad[3:] != 0)
    before = m.params['log_scales'].detach().clone()
    for _ in range(3):
        m.optimizer.step()
    after = m.params['log_scales'].detach()
    assert torch.equal(after[:3, 1:], before[:3, 1:])   # Adam never moves constrained entries
    assert not torch.equal(after[:3, 0], before[:3, 0])


@pytest.mark.parametrize('gtype', [LINE, SURFACE, POINT])
def test_promotion_keeps_the_shape_and_puts_the_dominant_axis_first(gtype):
    m = random_model(1, seed=3)
    scales = {LINE: [0.02, 0.3, 0.03], SURFACE: [0.2, 0.01, 0.25], POINT: [0.05, 0.06, 0.04]}
    with torch.no_grad():
        m.params['log_scales'][:] = torch.log(torch.tensor([scales[gtype]]))
    R0 = m.rotations().detach()[0]
    m.types[:] = gtype
    m.promote(torch.tensor([0]))
    assert m.states[0] == STABLE
    s = m.effective_scales().detach()[0]
    u = m.rotations().detach()[0][:, 0]
    if gtype == LINE:
        assert s[0] == pytest.approx(0.3, rel=1e-5)
        assert s[1] == pytest.approx(0.3 / (0.3 / math.sqrt(0.02 * 0.03)), rel=1e-5)
        assert abs(float(u @ R0[:, 1])) == pytest.approx(1, abs=1e-5)
    elif gtype == SURFACE:
        assert s[0] == pytest.approx(0.01, rel=1e-5)
        assert s[1] == pytest.approx(math.sqrt(0.2 * 0.25), rel=1e-5)
        assert abs(float(u @ R0[:, 1])) == pytest.approx(1, abs=1e-5)   # normal
    else:
        assert torch.allclose(s, torch.full((3,), (0.05 * 0.06 * 0.04) ** (1 / 3)))
    assert torch.det(m.rotations().detach()[0]) == pytest.approx(1, abs=1e-5)


def test_edits_keep_adam_rows_with_their_gaussians():
    m = random_model(6)
    (m.means.sum() + m.params['sh_dc'].pow(2).sum() + m.effective_scales().sum()).backward()
    m.optimizer.step()
    st = m.optimizer.state[m.params['means']]
    # Give each row a recognisable moment.
    st['exp_avg'][:] = torch.arange(6.0)[:, None].expand(6, 3)
    keep = torch.tensor([True, False, True, True, False, True])
    ids = torch.nonzero(keep)[:, 0]
    old_means = m.means.detach()[ids].clone()
    m.keep(keep)
    st = m.optimizer.state[m.params['means']]
    assert len(m) == 4 and m.params['means'] is m.optimizer.param_groups[0]['params'][0]
    assert torch.equal(st['exp_avg'][:, 0], ids.float())
    assert torch.equal(m.means.detach(), old_means)
    m.append(m.rows(torch.tensor([0, 1])))
    st = m.optimizer.state[m.params['means']]
    assert len(m) == 6 and st['exp_avg'].shape == (6, 3)
    assert torch.all(st['exp_avg'][4:] == 0) and torch.all(st['exp_avg_sq'][4:] == 0)
    for name, p in m.params.items():
        s = m.optimizer.state.get(p)
        if s:  # sh_rest is empty at degree 0 and never gets a state
            assert s['exp_avg'].shape == p.shape, name
    assert m.types.shape == (6,) and m.states.dtype == torch.int64
    assert int((m.states == WEAK).sum()) == 6


def test_row_subsets_of_scales_and_axes_match_the_whole_model():
    m = random_model(8, seed=5)
    m.types[:] = torch.tensor([LINE, SURFACE, POINT, LINE, SURFACE, POINT, LINE, SURFACE])
    m.promote(torch.tensor([0, 1, 2]))                 # Stable and Weak rows mixed
    idx = torch.tensor([7, 0, 4, 1, 2])
    assert torch.equal(m.effective_scales(idx), m.effective_scales()[idx])
    axes = m.dominant_axes(idx)
    assert torch.allclose(axes, m.dominant_axes()[idx])
    axes.sum().backward()                                # still differentiable in quats
    assert m.params['quats'].grad[idx].abs().sum() > 0
    assert m.params['quats'].grad[[3, 5, 6]].abs().sum() == 0
