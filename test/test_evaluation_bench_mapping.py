"""`mmdslam bench mapping`: tracker-fed inputs, oracle label, scene split, held-out scoring."""
import argparse
import dataclasses

import cv2
import numpy as np
import pytest
import torch

from mmdslam_ros.evaluation import bench_mapping as bm
from mmdslam_ros.evaluation.render_eval import held_out_views, score_views
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.tracking.config import TrackerConfig

TINY = ['--scenes', 'atlanta_room@11', '--real', '--frames', '12', '--iterations', '24',
        '--refine', '4', '--train-scale', '0.25', '--jobs', '1', '--threads', '1',
        '--points', '50', '--skip-raster', '--presets', 'default']


def parse(argv):
    ap = argparse.ArgumentParser()
    bm.add_arguments(ap)
    return ap.parse_args(argv)


@pytest.fixture(scope='module')
def prepared():
    """A small synthetic sequence tracked by the tracker core, with the oracle stream."""
    args = parse(TINY + ['--oracle'])
    return args, bm.prepare('synthetic', 'atlanta_room@11', args, TrackerConfig())


def test_default_bench_feeds_the_mapper_the_trackers_keyframes_and_poses(prepared):
    args, prep = prepared
    assert not parse([]).oracle, 'the default bench must not use ground-truth inputs'
    assert {t[5] for t in bm.task_list(parse([]))} == {'tracker'}
    assert prep.tracking['keyframes'] >= 2 and prep.tracking['lines_in_keyframes'] > 0
    name, frames, camera, _ = bm.load_frames('synthetic', 'atlanta_room@11', args)
    res = bm.run_task(prep, 'default', '+MMGE+SSO', True, True, 0, 'tracker',
                      bm.run_opts(args))
    final = prep.events[-1][1]           # the tracker's keyframe poses after its last BA
    assert set(res['keyframe_poses']) == set(final)
    kf_stamps = [kf.stamp for kfs, _ in prep.events for kf in kfs]
    for kid, T in res['keyframe_poses'].items():
        assert np.array_equal(T, final[kid])
    gt = {f.stamp: f.gt_pose for f in frames}
    # Not ground truth: the tracker maps in its own frame (first keyframe at the origin).
    first = prep.events[0][0][0]
    assert not np.allclose(first.T_wc, gt[first.stamp], atol=1e-3)
    # The keyframes carry the tracker's own points, not depth samples of the oracle.
    assert len(first.points_w) and len(first.points_w) != args.points
    assert len(kf_stamps) == prep.tracking['keyframes']
    assert res['inputs'] == 'tracker' and res['iterations'] == 24


def test_tail_share_trains_every_keyframe_after_the_stream(prepared):
    # As the mapper node's tail in `mmdslam run`: the last share of the iterations comes
    # after the last keyframe and samples every keyframe, not the recent window.
    _, prep = prepared
    cfg = dataclasses.replace(MapperConfig(), train_scale=0.25, window_size=1, n_random_old=0)
    n_kf = sum(len(kfs) for kfs, _ in prep.events)
    assert n_kf >= 2
    live, _ = bm.train_on_stream(cfg, prep.events, 12 * n_kf)
    tailed, _ = bm.train_on_stream(cfg, prep.events, 12 * n_kf, tail=6 * n_kf)
    assert live.iteration == tailed.iteration == 12 * n_kf
    assert not live.refine_all_keyframes and tailed.refine_all_keyframes
    # A one-keyframe window trains each keyframe only while it is the latest: the first
    # gets its evenly spread share; with the tail it gets half of that plus its tail draws.
    first = min(live.views)
    assert live.views[first].trained == 12
    assert tailed.views[first].trained > 6
    assert bm.run(parse(['--tail-share', '1.0'])) == 2


def test_oracle_row_is_labelled_and_trained_on_aligned_ground_truth(prepared):
    args, prep = prepared
    tasks = bm.task_list(args)
    assert [t[1] for t in tasks if t[5] == 'oracle'] == ['+MMGE+SSO']
    rows = bm.bench_sequence(args, prep)
    assert [(r['row'], r['inputs']) for r in rows] == [
        ('3DGS', 'tracker'), ('+MMGE', 'tracker'), ('+MMGE+SSO', 'tracker'),
        ('+MMGE+SSO', 'oracle')]
    # The oracle's keyframes are at the tracker's keyframes, at their true poses moved
    # into the map frame of the held-out views.
    tracker_kfs = [kf for kfs, _ in prep.events for kf in kfs]
    oracle_kfs = [kf for kfs, _ in prep.oracle for kf in kfs]
    assert [k.stamp for k in oracle_kfs] == [k.stamp for k in tracker_kfs]
    for o, t in zip(oracle_kfs, tracker_kfs):
        assert np.linalg.norm(o.T_wc[:3, 3] - t.T_wc[:3, 3]) < 0.05   # tracking error
        assert not np.array_equal(o.T_wc, t.T_wc)


def test_scene_split_keeps_test_scenes_out_of_the_development_list(tmp_path):
    dev = {bm.parse_scene(s)[:2] for s in bm.DEV_SCENES}
    test = [bm.parse_scene(s)[:2] for s in bm.TEST_SCENES]
    assert test and not set(bm.TEST_SCENES) & set(bm.DEV_SCENES)
    assert not set(test) & dev, 'a test scene (layout, seed) is a development scene'
    args = parse(['--data-dir', str(tmp_path)])
    sources, notes = bm.split_sources(args)
    assert [s for _, s in sources] == list(bm.TEST_SCENES)      # real pieces absent here
    assert len(notes) == 2 and all('skipped' in n for n in notes)
    (tmp_path / bm.REAL_PIECES[0]).mkdir()
    sources, _ = bm.split_sources(args)
    assert sources[-1] == ('folder', str(tmp_path / bm.REAL_PIECES[0]))
    dev_sources, dev_notes = bm.split_sources(parse(['--split', 'dev']))
    assert [s for _, s in dev_sources] == list(bm.DEV_SCENES) and not dev_notes
    assert bm.parse_scene('office_boxes@12+noise') == ('office_boxes', 12, True)
    with pytest.raises(ValueError, match='seed'):
        bm.parse_scene('office_boxes@x')


PAPER = {'conversion_interval': 1000, 'point_ratio': float('inf'),
         'pair_ratio': float('inf'), 'tss_min_seen': 0, 'dir_stable_only': False,
         'dir_segment_deg': 90.0, 'atlanta_snap_deg': 90.0, 'init_discs': False,
         'init_lines': False, 'lambda_shape': 0.2, 'dir_surfaces': False,
         'structural_visible_only': False, 'lambda_ssim': 0.0}


def test_paper_preset_sets_exactly_the_paper_rules():
    from mmdslam_ros.mapping.presets import available_presets, load_preset, preset_values
    assert 'paper' in available_presets()
    assert preset_values('paper') == PAPER
    cfg, default = load_preset('paper'), MapperConfig()
    for f in dataclasses.fields(MapperConfig):
        want = PAPER.get(f.name, getattr(default, f.name))
        assert getattr(cfg, f.name) == want, f.name
    assert load_preset('default') == default
    assert load_preset('paper', tss_n=3).tss_n == 3
    with pytest.raises(ValueError, match='unknown mapper preset'):
        load_preset('no_such_preset')


def test_paper_preset_promotes_without_gates_and_guides_weak_lines():
    import torch

    from mmdslam_ros.mapping.evolution import strategy_from_config, update_tss
    from mmdslam_ros.mapping.gaussians import LINE, STABLE, GaussianModel
    from mmdslam_ros.mapping.losses import reference_directions
    from mmdslam_ros.mapping.presets import load_preset
    promoted = {}
    for name in ('default', 'paper'):
        cfg = load_preset(name)
        st = strategy_from_config(cfg)
        model = GaussianModel(0, torch.device('cpu'))
        # A flat ribbon typed line: s_mid / s_min = 3 > pair_ratio 1.5, never rendered.
        model.append(GaussianModel.new_rows(torch.zeros(1, 3), torch.tensor([[1.0, .03, .01]]),
                                            torch.full((1, 3), 0.5),
                                            types=torch.tensor([LINE])))
        for _ in range(cfg.tss_n):
            update_tss(model, st.line_ratio, st.surface_ratio, st.tss_n, st.point_ratio,
                       st.tss_min_seen, st.pair_ratio)
        promoted[name] = bool(model.states[0] == STABLE)
        # Eq. 18: a line 30 degrees off the only Atlanta direction still gets it.
        axis = torch.tensor([[np.cos(np.pi / 6), np.sin(np.pi / 6), 0.0]], dtype=torch.float32)
        _, ok = reference_directions(torch.zeros(1, 3), axis, None,
                                     torch.tensor([[1.0, 0.0, 0.0]]), cfg.dir_radius,
                                     cfg.atlanta_snap_deg, cfg.dir_segment_deg)
        promoted[name + '_guided'] = bool(ok[0])
    assert promoted == {'default': False, 'paper': True, 'default_guided': False,
                        'paper_guided': True}


def test_paper_preset_initialises_every_row_alike(prepared):
    from mmdslam_ros.mapping.mapper import Mapper
    from mmdslam_ros.mapping.presets import load_preset
    _, prep = prepared
    kf = prep.events[0][0][0]
    scales = {}
    for name in ('default', 'paper'):
        for mmge in (False, True):
            m = Mapper(dataclasses.replace(load_preset(name), use_multimeta=mmge,
                                           train_scale=0.25, seed=0), device='cpu')
            m.add_keyframe(kf)
            m.apply_pending()
            scales[name, mmge] = m.model.params['log_scales'].detach().clone()
    assert torch_equal(scales['paper', False], scales['paper', True])
    assert not torch_equal(scales['default', False], scales['default', True])


def torch_equal(a, b) -> bool:
    return a.shape == b.shape and bool((a == b).all())


class SceneRenderer:
    """A perfect map: the synthetic scene ray-cast at the asked pose, slightly blurred."""

    def __init__(self, scene, A=np.eye(4)):
        self.scene, self.A = scene, A     # A: map frame -> scene world

    def render_exposures(self, camera, T_wc, stamps):
        from mmdslam_ros.datasets.synthetic import render_view
        color, depth = render_view(self.scene, camera, self.A @ T_wc)
        color = cv2.GaussianBlur(color, (3, 3), 0)
        return [color.copy() for _ in stamps], depth, (depth > 0).astype(np.float32)


def test_tracked_and_ground_truth_pose_scores_differ_when_tracking_has_error():
    from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence
    from mmdslam_ros.geometry import so3_exp
    seq = SyntheticSequence(SyntheticConfig(scene='atlanta_room', width=96, height=72,
                                            n_frames=21, seed=3))
    frames = [seq[i] for i in range(len(seq))]
    stamps = np.array([f.stamp for f in frames])
    # A tracker whose map frame is a rigid B away from the world, without error: both
    # poses agree once aligned.
    B = np.eye(4)
    B[:3, :3], B[:3, 3] = so3_exp(np.array([0.1, -0.2, 0.3])), [0.5, -1.0, 0.2]
    poses = np.array([np.linalg.inv(B) @ f.gt_pose for f in frames])
    views, A = held_out_views(frames, stamps, poses, kf_stamps=[stamps[0], stamps[10]])
    assert [v.index for v in views] == [5, 15, 20]
    assert np.allclose(A, B, atol=1e-9)
    exact = score_views(SceneRenderer(seq.scene, B), views)
    assert np.allclose(exact['psnr_track_per_frame'], exact['psnr_gt_per_frame'], atol=1e-6)
    # Now a 2-degree error on the held-out frames' tracked poses only.
    bad = poses.copy()
    for i in (5, 15, 20):
        bad[i, :3, :3] = bad[i, :3, :3] @ so3_exp(np.array([0.0, np.deg2rad(2.0), 0.0]))
    views, A = held_out_views(frames, stamps, bad, kf_stamps=[stamps[0], stamps[10]])
    s = score_views(SceneRenderer(seq.scene, A), views)
    assert s['psnr_gt'] > s['psnr_track'] + 3.0
    assert abs(s['psnr_gt'] - exact['psnr_gt']) < 1.0
    assert s['eval_frames'] == [5, 15, 20]


def test_held_out_views_need_ground_truth_to_align():
    from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence
    seq = SyntheticSequence(SyntheticConfig(width=32, height=24, n_frames=6))
    frames = [dataclasses.replace(seq[i], gt_pose=None) for i in range(6)]
    with pytest.raises(ValueError, match='ground-truth pose'):
        held_out_views(frames, [f.stamp for f in frames], np.tile(np.eye(4), (6, 1, 1)), [])


def test_oracle_depth_points_lie_on_the_depth(prepared):
    from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence
    f = SyntheticSequence(SyntheticConfig(width=64, height=48, n_frames=4))[3]
    pts, cols = bm.sample_depth_points(f, 50, np.random.default_rng(0))
    assert pts.shape == (50, 3) and cols.dtype == np.uint8
    T_cw = np.linalg.inv(f.gt_pose)
    pc = pts @ T_cw[:3, :3].T + T_cw[:3, 3]
    uv = np.round(f.camera.project(pc)).astype(int)
    assert np.allclose(pc[:, 2], f.depth[uv[:, 1], uv[:, 0]], rtol=1e-4)


def test_bench_rows_are_the_mean_over_seeds():
    counts = {'weak_point': 4, 'stable_line': 1}
    runs = [{'psnr_track': 30.0 + d, 'ssim_track': 0.9 + d / 100, 'psnr_gt': 31.0 + d,
             'ssim_gt': 0.9, 'psnr_track_train_res': 33.0 + d, 'ssim_track_train_res': 0.95,
             'its_per_s': 10.0 * (1 + d), 'n_gaussians': 100 + d,
             'param_mb': 1.0, 'peak_rss_mb': 200.0 + d, 'counts': counts,
             'density': {'n_split': 10 + 2 * d}, 'seed': d, 'row': '3DGS',
             'keyframe_poses': {}} for d in (0, 1)]
    res = bm.mean_over_seeds(runs)
    assert res['psnr_track'] == 30.5 and res['psnr_track_per_seed'] == [30.0, 31.0]
    assert res['psnr_gt'] == 31.5 and res['seeds'] == [0, 1]
    assert res['psnr_track_train_res'] == 33.5 and res['ssim_track_train_res'] == 0.95
    assert res['psnr_std'] == 0.5 and res['peak_rss_mb'] == 201.0
    assert abs(res['ssim_track'] - 0.905) < 1e-12 and res['its_per_s'] == 15.0
    assert res['density'] == {'n_split': 11} and 'keyframe_poses' not in res
    args = parse([])
    assert args.refine < args.iterations and args.presets == ['default', 'paper']
    assert parse(['--seeds', '3', '4', '5']).seeds == [3, 4, 5]


def test_count_marks_record_the_map_over_time_without_changing_training(prepared):
    _, prep = prepared
    cfg = dataclasses.replace(MapperConfig(), train_scale=0.25, conversion_interval=5,
                              densify_interval=5, densify_start=0, tss_n=1, tss_min_seen=0)
    assert bm.count_marks(24, 4) == [6, 12, 18, 24] and bm.count_marks(24, 0) == []
    history = []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)     # bit-equal runs: no parallel float reductions
    try:
        marked, _ = bm.train_on_stream(cfg, prep.events, 24, marks=[6, 12, 18, 24], tail=4,
                                       history=history)
        plain, _ = bm.train_on_stream(cfg, prep.events, 24, tail=4)
    finally:
        torch.set_num_threads(threads)
    # Same training: stopping at the marks changes no step.
    assert torch.equal(marked.model.means, plain.model.means)
    assert torch.equal(marked.model.types, plain.model.types)
    assert [h['iteration'] for h in history] == [6, 12, 18, 24]
    assert history[-1]['counts'] == plain.model.counts()
    assert history[-1]['density'] == plain.stats()['density']
    # The map evolved between the marks (promotions are counted as they happen).
    assert history[-1]['density']['n_promoted'] > history[0]['density']['n_promoted'] >= 0
    assert sum(v for k, v in history[-1]['counts'].items() if k.startswith('stable')) > 0
    line = bm.format_history(history[:1])
    c = history[0]['counts']
    assert line == (f"6: {c['weak_point']}/{c['weak_line']}/{c['weak_surface']}|"
                    f"{c['stable_point']}/{c['stable_line']}/{c['stable_surface']}")
    mean = bm.mean_history([{'history': history}, {'history': history}])
    assert mean == history


def test_bench_gives_the_same_rows_in_a_worker_pool_as_in_process(prepared, capsys):
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    args, prep = prepared
    args = parse(TINY + ['--seeds', '0', '1'])
    serial = bm.bench_sequence(args, prep)
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context('spawn'),
                             max_tasks_per_child=1) as pool:
        pooled = bm.bench_sequence(args, prep, pool)
    assert [r['row'] for r in serial] == ['3DGS', '+MMGE', '+MMGE+SSO']
    # Each run says when it ends, serial and pooled: 3 rows x 2 seeds, counted 1..6 twice.
    done = [ln for ln in capsys.readouterr().out.splitlines() if ' done after ' in ln]
    assert [ln.split()[1] for ln in done] == [f'{k}/6' for k in range(1, 7)] * 2
    assert sum('default +MMGE+SSO (tracker) seed 1, PSNR track' in ln for ln in done) == 2
    for a, b in zip(serial, pooled):
        # Equal to float noise: under pytest the pooled runs have differed from the serial
        # ones by ~1e-4 dB since the mapper's commit e2f7dc3 (bit-equal outside pytest).
        assert np.allclose(a['psnr_track_per_seed'], b['psnr_track_per_seed'], atol=1e-3)
        assert a['counts'] == b['counts'] and a['iterations'] == b['iterations'] == 24


def test_bench_rejects_bad_overrides_presets_and_scenes(capsys):
    cfg = bm.config_overrides(parse(['--set', 'init_lines=true', '--set', 'tss_n=3']))
    assert cfg.init_lines is True and cfg.tss_n == 3
    for argv, words in ((['--set', 'no_such_field=1'], 'no_such_field'),
                        (['--set', 'tss_n'], 'KEY=VALUE'),
                        (['--presets', 'nope'], 'unknown mapper preset'),
                        (['--scenes', 'atlanta_room@zz'], 'seed')):
        assert bm.run(parse(argv)) == 2
        assert words in capsys.readouterr().err


def test_bench_run_prints_the_table_and_skips_missing_real_pieces(tmp_path, capsys):
    argv = [a for a in TINY if a != '--real'] + ['--data-dir', str(tmp_path / 'none'),
                                                 '--out', str(tmp_path / 'o')]
    assert bm.run(parse(argv)) == 0
    out = capsys.readouterr().out
    assert 'skipped' in out and bm.REAL_PIECES[0] in out
    assert 'psnr_track' in out and 'psnr_gt' in out and 'peak_rss_mb' in out
    # Under each row: counts at the 6 marks, the evolution counters, PSNR in / out.
    assert out.count('counts over time') == 3 and out.count(' 24: ') == 3
    assert out.count('promoted ') == 3 and out.count('full-row mask') == 3
    import json
    res = json.loads((tmp_path / 'o' / 'results.json').read_text())
    assert [r['inputs'] for r in res['mapping']] == ['tracker'] * 3
    assert all(r['n_gaussians'] > 0 and r['peak_rss_mb'] > 0 for r in res['mapping'])
    # Trained at 0.25, each row is also scored at that resolution, where its Gaussians
    # were fitted: there it reads higher than at the input resolution.
    assert out.count('at training res') == 3 and 'psnr_train_res' in out
    assert all(r['psnr_track_train_res'] > r['psnr_track'] + 0.5 for r in res['mapping'])
    assert (tmp_path / 'o' / 'atlanta_room_11' / 'renders.png').is_file()


def test_views_at_scale_resize_images_depth_and_intrinsics_alike(prepared):
    _, prep = prepared
    v = prep.views[0]
    (lo,) = bm.views_at_scale([v], 0.25)
    h, w = v.color.shape[:2]
    assert lo.color.shape == (h // 4, w // 4, 3) and lo.depth.shape == (h // 4, w // 4)
    assert (lo.camera.width, lo.camera.height) == (w // 4, h // 4)
    assert lo.camera.fx == pytest.approx(v.camera.fx / 4)
    # Area-averaged colour, nearest depth (no depth mixed across an edge), same poses.
    assert np.allclose(lo.color.mean((0, 1)), v.color.mean((0, 1)), atol=1.0)
    assert set(np.unique(lo.depth)) <= set(np.unique(v.depth))
    assert lo.T_tracked is v.T_tracked and lo.stamp == v.stamp


def test_run_outputs_score_renders_at_tracked_and_at_ground_truth_poses(tmp_path):
    from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence
    from mmdslam_ros.geometry import so3_exp
    from mmdslam_ros.pipeline.render_metrics import render_metrics
    seq = SyntheticSequence(SyntheticConfig(scene='office_boxes', width=96, height=72,
                                            n_frames=16, seed=4))
    poses = np.array(seq.gt_poses, dtype=np.float64)
    for i in (5, 15):                       # the held-out frames (0 and 10 are keyframes)
        poses[i, :3, :3] = poses[i, :3, :3] @ so3_exp(np.array([np.deg2rad(2.0), 0, 0]))
    res = render_metrics(tmp_path, seq, 16, [seq.stamps[0], seq.stamps[10]],
                         SceneRenderer(seq.scene), (np.array(seq.gt_poses), poses),
                         np.arange(16), tracked=(seq.stamps, poses))
    assert res['eval_frames'] == res['eval_frames_track'] == 2
    assert res['psnr_db'] > res['psnr_track_db'] + 3.0
    assert res['ssim'] > res['ssim_track']
    assert (tmp_path / 'renders.png').is_file()


def test_a_yaml_preset_names_its_maps_by_the_file_stem(prepared, tmp_path):
    from pathlib import Path
    _, prep = prepared
    preset = tmp_path / 'rules' / 'my_rules.yaml'
    preset.parent.mkdir()
    preset.write_text('mapper:\n  ros__parameters:\n    tss_n: 3\n')
    out = tmp_path / 'o'
    opts = bm.run_opts(parse(TINY + ['--out', str(out)]))
    res = bm.run_task(prep, str(preset), '3DGS', False, False, 0, 'tracker', opts)
    # One file beside the others, not folders made of the preset's path.
    assert sorted(p.relative_to(out) for p in out.rglob('*.ply')) == [
        Path('atlanta_room_11/map_my_rules_tracker_3DGS_s0.ply')]
    assert res['preset'] == str(preset) and res['iterations'] == 24


def test_rows_option_runs_only_the_named_ablation_rows():
    tasks = bm.task_list(parse(TINY + ['--rows', 'full', '3dgs', '--seeds', '0', '1']))
    assert [(t[1], t[4]) for t in tasks] == [('3DGS', 0), ('3DGS', 1), ('+MMGE+SSO', 0),
                                             ('+MMGE+SSO', 1)]
    assert [t[1] for t in bm.task_list(parse(TINY))] == ['3DGS', '+MMGE', '+MMGE+SSO']
    with pytest.raises(SystemExit):
        parse(TINY + ['--rows', 'sso'])
