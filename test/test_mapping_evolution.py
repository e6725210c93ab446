"""Multi-Meta evolution: classification, TSS conversion, typed clone/split/merge (eq. 13)."""
import math

import pytest
import torch

from mmdslam_ros.mapping.evolution import (
    DefaultStrategy,
    MultiMetaStrategy,
    align_axis_quats,
    classify,
    clone_rows,
    update_tss,
)
from mmdslam_ros.mapping.gaussians import LINE, POINT, STABLE, SURFACE, WEAK, GaussianModel

LRS = {'means': 1e-2, 'quats': 1e-2, 'log_scales': 1e-2, 'opacity_logits': 1e-2,
       'sh_dc': 1e-2, 'sh_rest': 1e-3}


def model_with(means, scales, quats=None, opacity=0.5):
    m = GaussianModel()
    means = torch.as_tensor(means, dtype=torch.float32)
    m.append(GaussianModel.new_rows(means, torch.as_tensor(scales, dtype=torch.float32),
                                    torch.rand(means.shape[0], 3), opacity, quats))
    m.create_optimizer(LRS)
    return m


def tag_adam(m):
    """Give every Gaussian a recognisable exp_avg row (its index + 1) in every group."""
    before = {n: p.detach().clone() for n, p in m.params.items()}
    loss = sum(p.sum() for p in m.params.values()) + m.effective_scales().sum()
    loss.backward()
    m.optimizer.step()
    m.optimizer.zero_grad()
    with torch.no_grad():   # only the moments matter here: undo the step itself
        for n, p in m.params.items():
            p.copy_(before[n])
    for p in m.params.values():
        st = m.optimizer.state.get(p)
        if st:
            view = st['exp_avg'].reshape(p.shape[0], -1)
            view[:] = (torch.arange(p.shape[0], dtype=torch.float32) + 1)[:, None]


def adam_tag(m, name='means'):
    return m.optimizer.state[m.params[name]]['exp_avg'][:, 0]


def test_classification_of_needle_pancake_and_ball():
    s = torch.tensor([[0.5, 0.02, 0.02], [0.01, 0.3, 0.28], [0.1, 0.09, 0.11],
                      [0.02, 0.5, 0.03]])
    assert classify(s, 3.0, 3.0).tolist() == [LINE, SURFACE, POINT, LINE]


def test_tss_increments_resets_and_promotes_at_n():
    m = model_with(torch.zeros(2, 3), [[0.5, 0.02, 0.02], [0.1, 0.1, 0.1]])
    m.types[:] = POINT
    promoted = update_tss(m, 3.0, 3.0, tss_n=3)   # first is now a line: TSS reset
    assert promoted == 0 and m.tss.tolist() == [0, 1] and m.types.tolist() == [LINE, POINT]
    update_tss(m, 3.0, 3.0, 3)
    assert m.tss.tolist() == [1, 2]
    with torch.no_grad():                          # the ball flattens: reset again
        m.params['log_scales'][1] = torch.log(torch.tensor([0.01, 0.1, 0.1]))
    update_tss(m, 3.0, 3.0, 3)
    assert m.tss.tolist() == [2, 0] and m.types.tolist() == [LINE, SURFACE]
    assert update_tss(m, 3.0, 3.0, 3) == 1
    assert m.states.tolist() == [STABLE, WEAK]
    # Stable ones keep their type even when their scales would say otherwise.
    with torch.no_grad():
        m.params['log_scales'][0, 0] = math.log(0.02)
    update_tss(m, 3.0, 3.0, 3)
    assert m.types[0] == LINE and m.states[0] == STABLE


def test_anisotropic_points_are_not_forced_isotropic():
    # both ratios 2.5 < 3: a "point", yet s_max / s_min = 6.25
    m = model_with(torch.zeros(2, 3), [[0.25, 0.1, 0.04], [0.1, 0.11, 0.1]])
    for _ in range(3):
        update_tss(m, 3.0, 3.0, tss_n=2, point_ratio=1.5)
    assert m.types.tolist() == [POINT, POINT] and m.tss.tolist() == [3, 2]  # ball froze at 2
    assert m.states.tolist() == [WEAK, STABLE]


def test_tss_counts_only_gaussians_trained_since_the_last_classification():
    m = model_with(torch.zeros(2, 3), [[0.1, 0.1, 0.1]] * 2)
    for _ in range(3):
        m.seen[:] = torch.tensor([12, 3])          # the second was barely rendered
        update_tss(m, 3.0, 3.0, tss_n=3, min_seen=10)
    assert m.tss.tolist() == [3, 0] and m.states.tolist() == [STABLE, WEAK]
    assert m.seen.tolist() == [0, 0]


def test_clone_keeps_type_and_is_weak():
    m = model_with(torch.zeros(1, 3), [[0.5, 0.02, 0.02]])
    m.types[:] = LINE
    m.promote(torch.tensor([0]))
    rows = clone_rows(m, torch.tensor([0]))
    assert rows['types'].tolist() == [LINE] and rows['states'].tolist() == [WEAK]
    m.append(rows)
    s = m.effective_scales().detach()
    assert torch.allclose(s[1], s[0])           # same footprint, now with 3 free scales
    assert torch.equal(m.means[0], m.means[1])


def test_line_split_along_dominant_axis_eq13():
    u = torch.tensor([[1.0, 2.0, 0.5]]) / math.sqrt(5.25)
    mu = torch.tensor([[0.3, -0.2, 1.0]])
    m = model_with(torch.cat([mu, torch.tensor([[5.0, 5, 5]])]),
                   [[0.4, 0.02, 0.02], [0.01, 0.01, 0.01]],
                   torch.cat([align_axis_quats(u), torch.tensor([[1.0, 0, 0, 0]])]))
    m.types[0] = LINE
    m.promote(torch.tensor([0]))
    tag_adam(m)
    strat = MultiMetaStrategy(split_phi=1.0, percent_dense=0.01)
    state = strat.initialize_state(scene_extent=1.0)
    strat.clone_and_split(m, state, avg=torch.tensor([1.0, 0.0]))
    assert len(m) == 3 and state['n_split'] == 1
    # The untouched Gaussian keeps its Adam row; the children start from zero.
    assert adam_tag(m).tolist() == [2.0, 0.0, 0.0]
    kids = m.means.detach()[1:]
    expect = torch.cat([mu - 0.5 * 0.4 * u, mu + 0.5 * 0.4 * u])
    assert torch.allclose(kids, expect, atol=1e-5)
    s = m.effective_scales().detach()[1:]
    assert torch.allclose(s, torch.tensor([[0.2, 0.02, 0.02]] * 2), atol=1e-6)
    assert m.types[1:].tolist() == [LINE, LINE] and m.states[1:].tolist() == [WEAK, WEAK]
    dirs = m.rotations().detach()[1:, :, 0]
    assert torch.allclose((dirs @ u[0]).abs(), torch.ones(2), atol=1e-5)


def test_surface_split_into_in_plane_triangle():
    normal = torch.tensor([[0.0, 0.0, 1.0]])
    m = model_with(torch.zeros(1, 3), [[0.01, 0.3, 0.3]], align_axis_quats(normal))
    m.types[0] = SURFACE
    m.promote(torch.tensor([0]))
    strat = MultiMetaStrategy(split_phi=1.0)
    state = strat.initialize_state(1.0)
    strat.clone_and_split(m, state, avg=torch.tensor([1.0]))
    assert len(m) == 3 and m.types.tolist() == [SURFACE] * 3
    p = m.means.detach()
    assert torch.allclose(p[:, 2], torch.zeros(3), atol=1e-6)          # in the plane
    assert torch.allclose(p.norm(dim=1), torch.full((3,), 0.15), atol=1e-5)
    assert torch.allclose(p.mean(0), torch.zeros(3), atol=1e-6)         # a centred triangle
    d = torch.pdist(p)
    assert torch.allclose(d, torch.full((3,), 0.15 * math.sqrt(3)), atol=1e-5)
    s = m.effective_scales().detach()
    assert torch.allclose(s, torch.tensor([[0.01, 0.15, 0.15]] * 3), atol=1e-6)


def test_standard_split_and_clone_counts_for_weak():
    m = model_with(torch.zeros(3, 3), [[0.5, 0.4, 0.3], [0.001, 0.001, 0.001],
                                       [0.002, 0.002, 0.002]])
    tag_adam(m)
    strat = DefaultStrategy(percent_dense=0.01)
    state = strat.initialize_state(1.0)
    strat.clone_and_split(m, state, avg=torch.tensor([1.0, 1.0, 0.0]))
    # big one split into 2 sampled, small one cloned, the third untouched
    assert len(m) == 5 and state['n_clone'] == 1 and state['n_split'] == 1
    assert adam_tag(m).tolist() == [2.0, 3.0, 0.0, 0.0, 0.0]
    s = m.effective_scales().detach()
    assert torch.allclose(s[3:], torch.tensor([[0.5, 0.4, 0.3]]) / 1.6, atol=1e-6)
    assert int((m.states == WEAK).sum()) == 5


def test_merge_line_pairs_and_surface_triples():
    u = torch.tensor([[1.0, 0, 0]])
    line_q = align_axis_quats(u).expand(2, 4)
    surf_q = align_axis_quats(torch.tensor([[0.0, 0, 1]])).expand(3, 4)
    means = torch.tensor([[0.100, 0.1, 0.1], [0.106, 0.1, 0.1],            # two short lines
                          [1.001, 1.001, 1.001], [1.009, 1.001, 1.001],
                          [1.005, 1.008, 1.001],                            # three small discs
                          [3.0, 3.0, 3.0]])                                 # a lone line
    scales = [[0.004, 0.0005, 0.0005]] * 2 + [[0.0005, 0.004, 0.004]] * 3 \
        + [[0.004, 0.0005, 0.0005]]
    quats = torch.cat([line_q, surf_q, align_axis_quats(u)])
    m = model_with(means, scales, quats)
    m.types[:] = torch.tensor([LINE, LINE, SURFACE, SURFACE, SURFACE, LINE])
    m.promote(torch.arange(6))
    m.anchor[:] = torch.tensor([4, 5, 7, 8, 9, 3])     # seeding keyframes
    tag_adam(m)
    strat = MultiMetaStrategy(merge_distance=0.02, merge_scale=0.01)
    state = strat.initialize_state(1.0)
    strat.merge(m, state)
    assert len(m) == 3 and state['n_merge'] == 2
    assert adam_tag(m).tolist() == [6.0, 0.0, 0.0]   # the lone line kept its row
    s = m.effective_scales().detach()
    line = int(torch.nonzero((m.types == LINE) & (m.means.detach()[:, 0] < 1))[0])
    surf = int(torch.nonzero(m.types == SURFACE)[0])
    assert torch.allclose(m.means.detach()[line], torch.tensor([0.103, 0.1, 0.1]), atol=1e-6)
    assert s[line, 0] == pytest.approx(0.006, rel=1e-4)    # distance between centres
    assert s[line, 1] == pytest.approx(0.0005, rel=1e-4)
    mean_pair = float(torch.pdist(means[2:5]).mean())
    assert s[surf, 1] == pytest.approx(mean_pair, rel=1e-4)
    assert s[surf, 0] == pytest.approx(0.0005, rel=1e-4)
    assert m.states.tolist() == [STABLE] * 3
    # A merged Gaussian moves with its first member's keyframe (not a mean of ids).
    assert (m.anchor[line], m.anchor[surf]) == (4, 7) and 3 in m.anchor.tolist()


def test_prune_removes_transparent_and_huge():
    m = model_with(torch.zeros(3, 3), [[0.01] * 3, [0.01] * 3, [2.0] * 3])
    with torch.no_grad():
        m.params['opacity_logits'][1] = -10.0
    tag_adam(m)
    strat = DefaultStrategy(prune_opacity=0.005, prune_scale=0.5)
    state = strat.initialize_state(1.0)
    strat.prune(m, state)
    assert len(m) == 1 and adam_tag(m).tolist() == [1.0]


def test_ribbons_and_ovals_stay_weak_until_they_fit_the_stable_shape():
    # line with a flat (5:1) cross-section, oval surface (2.5:1 in plane), then their
    # canonical forms: a needle and a round disc.
    m = model_with(torch.zeros(4, 3), [[1.0, 0.1, 0.02], [0.01, 0.25, 0.1],
                                      [1.0, 0.03, 0.025], [0.01, 0.2, 0.18]])
    for _ in range(3):
        update_tss(m, 3.0, 3.0, tss_n=2, pair_ratio=1.5)
    assert m.types.tolist() == [LINE, SURFACE, LINE, SURFACE]
    assert m.states.tolist() == [WEAK, WEAK, STABLE, STABLE]
    assert m.tss.tolist()[:2] == [2, 2]                  # still counting
    # The promoted ones render (nearly) as before: their shape already fitted eqs. 11-12.
    s = m.effective_scales()
    assert torch.allclose(s[2].sort().values, torch.tensor([0.0274, 0.0274, 1.0]), atol=1e-3)
    assert torch.allclose(s[3].sort().values, torch.tensor([0.01, 0.1897, 0.1897]), atol=1e-3)


@pytest.mark.parametrize('setting, quiet_steps, edit_step', [
    ({'densify_until': 10}, (20,), 10),          # 10: the last iteration that may edit
    ({'frozen': True}, (10, 20, 30), 40),        # Mapper.settled, then thawed
])
def test_no_density_control_or_conversion_while_the_map_may_not_change(setting, quiet_steps,
                                                                       edit_step):
    from types import SimpleNamespace
    m = model_with(torch.zeros(2, 3), [[0.5, 0.02, 0.02], [0.01, 0.01, 0.01]])
    strat = MultiMetaStrategy(densify_interval=10, densify_start=0, conversion_interval=10,
                              tss_n=1, tss_min_seen=0, grad_threshold=1e-6, **setting)
    state = strat.initialize_state(1.0)

    def info():
        means2d = torch.zeros(len(m), 2, requires_grad=True)
        means2d.grad = torch.ones(len(m), 2)          # every Gaussian wants densifying
        return SimpleNamespace(means2d=means2d, alpha=torch.zeros(8, 8),
                               radii=torch.ones(len(m)))

    for step in quiet_steps:
        strat.step_post_backward(m, info(), state, step)
    assert len(m) == 2 and state['n_clone'] == state['n_split'] == state['n_promoted'] == 0
    assert m.states.tolist() == [WEAK, WEAK]
    strat.frozen = False
    strat.step_post_backward(m, info(), state, edit_step)
    assert state['n_clone'] + state['n_split'] == 2 and state['n_promoted'] > 0
