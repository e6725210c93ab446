"""Ablation diagnostics: type-dominance mask, pooled in/out PSNR, typed evolution counters."""
import math

import numpy as np
import torch
from test_mapping_evolution import model_with

from mmdslam_ros.camera import Camera
from mmdslam_ros.evaluation import type_coverage as tc
from mmdslam_ros.evaluation.bench_mapping import format_density, score_in_full_mask
from mmdslam_ros.mapping.evolution import MultiMetaStrategy, align_axis_quats
from mmdslam_ros.mapping.gaussians import LINE, POINT, SURFACE, WEAK


def test_type_weights_and_mask_on_a_line_beside_a_point():
    # Camera at the origin looking down +z: a line Gaussian on the left half of the
    # image, a point Gaussian on the right, nothing at the top-right corner.
    cam = Camera(40.0, 40.0, 19.5, 9.5, 40, 20)
    m = model_with([[-0.5, 0.0, 2.0], [0.5, 0.0, 2.0]], [[0.2, 0.05, 0.05], [0.1, 0.1, 0.1]],
                   align_axis_quats(torch.tensor([[1.0, 0, 0], [1.0, 0, 0]])), opacity=0.99)
    m.types[:] = torch.tensor([LINE, POINT])
    w = tc.type_weights(m, cam, np.eye(4), backend='torch')
    assert w.shape == (20, 40, 3)
    # The line's centre projects to u = 19.5 - 10 = 9.5, the point's to 29.5 (row 9.5).
    left, right = w[9:11, 9:11], w[9:11, 29:31]
    assert (left[..., 0] > 0.8).all() and (left[..., 1:] < 1e-3).all()
    assert (right[..., 2] > 0.8).all() and (right[..., :2] < 1e-3).all()
    assert w[0, 39].sum() < 1e-3                        # background only
    assert w.sum(-1).max() <= 1.0 + 1e-5                # the shares sum to alpha <= 1
    mask = tc.structure_mask(w)
    assert mask[9:11, 9:11].all() and not mask[9:11, 29:31].any() and not mask[0, 39]
    # Surface counts as structure too; a point never.
    m.types[:] = torch.tensor([SURFACE, SURFACE])
    assert tc.structure_mask(tc.type_weights(m, cam, np.eye(4), 'torch'))[9:11, 29:31].all()
    m.types[:] = torch.tensor([POINT, POINT])
    assert not tc.structure_mask(tc.type_weights(m, cam, np.eye(4), 'torch')).any()


def test_pooled_psnr_inside_and_outside_a_mask():
    # Two views: errors 0.03 (in channel units, squared summed over 3 channels) inside,
    # 0.0003 outside; pooled over the pixels, not averaged per view.
    e1 = np.full((2, 2), 0.0003)
    e1[0, 0] = 0.03
    e2 = np.full((2, 2), 0.0003)
    m1 = np.zeros((2, 2), bool)
    m1[0, 0] = True
    m2 = np.zeros((2, 2), bool)
    valid = np.ones((2, 2), bool)
    cov = [{'error': e1, 'valid': valid, 'structure': m1},
           {'error': e2, 'valid': valid, 'structure': m2}]
    r = tc.in_out_psnr(cov)
    assert math.isclose(r['psnr_in'], -10 * math.log10(0.01))           # 20 dB
    assert math.isclose(r['psnr_out'], -10 * math.log10(0.0001))        # 40 dB
    assert math.isclose(r['psnr_all'], -10 * math.log10((0.03 + 7 * 0.0003) / 24))
    assert r['structure_share'] == 1 / 8
    # Invalid pixels count nowhere; an empty selection is None, not an error.
    cov[0]['valid'] = ~m1
    r = tc.in_out_psnr(cov)
    assert r['psnr_in'] is None and r['structure_share'] == 0.0
    assert math.isclose(r['psnr_out'], 40.0)
    # Another map's mask: the same errors scored on the given pixels.
    r = tc.in_out_psnr(cov, [~m1, ~m2])
    assert math.isclose(r['psnr_in'], 40.0) and r['psnr_out'] is None
    render = np.full((1, 1, 3), 10, np.uint8)
    assert math.isclose(tc.squared_error(render, np.zeros_like(render))[0, 0],
                        3 * (10 / 255) ** 2)


def test_every_row_is_also_scored_in_the_full_rows_mask():
    err = np.array([[0.0003, 0.03]])
    own = np.array([[True, False]])
    full_mask = np.array([[False, True]])
    valid = np.ones((1, 2), bool)
    tasks = [('paper', '3DGS', False, False, 0, 'tracker'),
             ('paper', '+MMGE+SSO', True, True, 0, 'tracker')]
    done = [{'coverage': [{'error': err, 'valid': valid, 'structure': own}]},
            {'coverage': [{'error': err * 0, 'valid': valid, 'structure': full_mask}]}]
    score_in_full_mask(done, tasks)
    assert math.isclose(done[0]['psnr_in_full'], 20.0)       # the full row's pixel
    assert math.isclose(done[0]['psnr_out_full'], 40.0)
    assert done[0]['structure_share_full'] == 0.5
    assert all('coverage' not in r for r in done)


def test_typed_split_and_merge_counters():
    u = torch.tensor([[1.0, 0, 0]])
    quats = torch.cat([align_axis_quats(u).expand(3, 4),
                       align_axis_quats(torch.tensor([[0.0, 0, 1]])).expand(4, 4)])
    means = torch.tensor([[0.100, 0.1, 0.1], [0.106, 0.1, 0.1],              # 2 short lines
                          [2.0, 2.0, 2.0],                                     # a long line
                          [1.001, 1.001, 1.001], [1.009, 1.001, 1.001],
                          [1.005, 1.008, 1.001],                               # 3 small discs
                          [3.0, 0.0, 0.0]])                                    # a big disc
    scales = ([[0.004, 0.0005, 0.0005]] * 2 + [[0.3, 0.01, 0.01]]
              + [[0.0005, 0.004, 0.004]] * 3 + [[0.01, 0.3, 0.3]])
    m = model_with(means, scales, quats)
    m.types[:] = torch.tensor([LINE, LINE, LINE, SURFACE, SURFACE, SURFACE, SURFACE])
    m.promote(torch.arange(7))
    strat = MultiMetaStrategy(merge_distance=0.02, merge_scale=0.01)
    state = strat.initialize_state(1.0)
    strat.merge(m, state)
    assert state['n_merge'] == 2 and state['n_merge_line'] == 1
    assert state['n_merge_surface'] == 1
    # Split: a Stable line, a Stable surface and a Weak one (3DGS split).
    big = torch.nonzero(m.effective_scales().max(1).values > 0.2)[:, 0]
    assert big.numel() == 2
    m.states[big[0]] = WEAK
    strat.split_rows(m, big, state)
    kept = m.types[big[1]].item()
    assert state['n_split_line'] + state['n_split_surface'] == 1
    assert state['n_split_line' if kept == LINE else 'n_split_surface'] == 1
    text = format_density(state)
    assert 'merged 2 (line pairs 1, surface triples 1)' in text


def test_view_coverage_reuses_the_tracked_renders_of_score_views():
    # bench mapping scores each held-out view (score_views) and then measures its
    # coverage: the coverage must score the very renders score_views made, not
    # rasterise the tracked pose a second time.
    from mmdslam_ros.evaluation.render_eval import EvalView, score_views
    from mmdslam_ros.mapping.config import MapperConfig
    from mmdslam_ros.mapping.training import render_model
    cam = Camera(40.0, 40.0, 19.5, 9.5, 40, 20)
    m = model_with([[-0.5, 0.0, 2.0], [0.5, 0.0, 2.0]], [[0.2, 0.05, 0.05], [0.1, 0.1, 0.1]],
                   align_axis_quats(torch.tensor([[1.0, 0, 0], [1.0, 0, 0]])), opacity=0.99)
    m.types[:] = torch.tensor([LINE, POINT])
    cfg = MapperConfig(backend='torch')

    class Mapper:
        model, config, calls = m, cfg, []

        def color_camera(self, camera):
            return camera

        def render_exposures(self, camera, T_wc, stamps):
            self.calls.append(T_wc)
            with torch.no_grad():
                out = render_model(m, camera, T_wc, cfg)
            img = (out.color.clamp(0, 1) * 255).round().byte().numpy()
            return [img for _ in stamps], None, None

    rng = np.random.default_rng(0)
    views = [EvalView(i, rng.integers(0, 255, (20, 40, 3), dtype=np.uint8),
                      np.ones((20, 40), np.float32), cam, np.eye(4), np.eye(4), float(i))
             for i in range(2)]
    mapper = Mapper()
    scores = score_views(mapper, views)
    assert len(scores['track_colors']) == 2 and len(mapper.calls) == 4   # tracked + GT
    reused = tc.view_coverage(mapper, views, scores['track_colors'])
    assert len(mapper.calls) == 4                  # no second render of the tracked pose
    again = tc.view_coverage(mapper, views)
    assert len(mapper.calls) == 6
    for a, b in zip(reused, again):
        np.testing.assert_array_equal(a['error'], b['error'])
        np.testing.assert_array_equal(a['structure'], b['structure'])
    assert reused[0]['structure'].any()            # the line's pixels
