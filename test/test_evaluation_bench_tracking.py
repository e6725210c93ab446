"""`mmdslam bench tracking`: options, repeatable runs, RPE and lost-frame reporting."""
import json
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mmdslam_ros import cli
from mmdslam_ros.datasets.synthetic import SCENES as SYNTHETIC_SCENES
from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy
from mmdslam_ros.evaluation import bench_tracking as bench
from mmdslam_ros.evaluation.ate import ate_from_files
from mmdslam_ros.evaluation.jumps import frame_jumps
from mmdslam_ros.evaluation.rpe import rpe
from mmdslam_ros.evaluation.trajectory import read_tum_trajectory

N_FRAMES = 45  # 1.5 s at 30 Hz: enough for RPE pairs 1 s apart
SMALL = ['--scenes', 'lowtex_lines', '--tum', '--frames', str(N_FRAMES), '--width', '320',
         '--height', '240']


@pytest.fixture(scope='module')
def seq():
    return SyntheticSequence(noisy(SyntheticConfig('lowtex_lines', 320, 240, N_FRAMES)))


@pytest.fixture(scope='module')
def frames(seq):
    return [seq[i] for i in range(len(seq))]


def test_deterministic_runs_give_identical_trajectories(seq, frames):
    cfg = bench.tracker_config([], use_lines=True, deterministic=True)
    assert cfg.ba.local_mapping_thread is False and cfg.features.use_lines is True
    assert not any(getattr(cfg, f) for f in vars(cfg) if f.endswith('_thread'))
    first, (s1, p1) = bench.run_sequence('a', seq.camera, frames, True, cfg, seed=0)
    second, (s2, p2) = bench.run_sequence('a', seq.camera, frames, True, cfg, seed=0)
    assert len(s1) == N_FRAMES and first['ba_runs'] >= 2  # local BA did run (inline)
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(p1, p2)
    for key in ('ate_cm', 'rpe_t_cm', 'rpe_r_deg', 'keyframes', 'ba_runs'):
        assert first[key] == second[key]


def test_row_metrics_match_the_trajectory(seq, frames):
    cfg = bench.tracker_config([], use_lines=False, deterministic=True)
    row, (stamps, poses) = bench.run_sequence('lowtex', seq.camera, frames, False, cfg,
                                              seed=0)
    rel = rpe(seq.stamps, seq.gt_poses, stamps, poses, delta_s=1.0)
    assert row['lines'] == 'off' and row['untracked'] == 0
    assert row['rpe_t_cm'] == pytest.approx(100 * rel.trans_rmse)
    assert row['rpe_r_deg'] == pytest.approx(rel.rot_rmse_deg)
    assert row['rpe_pairs'] == N_FRAMES - 30
    jumps = frame_jumps(seq.stamps, seq.gt_poses, stamps, poses)
    assert row['jump_cm'] == pytest.approx(100 * jumps.max) and row['jump_at'] == jumps.at
    worst = np.argmax(jumps.jumps)
    assert row['jump_true_cm'] == pytest.approx(100 * jumps.true_motion[worst])
    assert 0 < row['jump_cm'] < 3 and bench.display_row(row)['jump_cm'] == \
        format(row['jump_cm'], '.3g')
    assert 0 < row['ate_cm'] < 3 and 0 < row['rpe_t_cm'] < 5


def test_lost_frames_are_counted_next_to_the_ate(seq, frames):
    blank = [replace(f, depth=np.zeros_like(f.depth)) for f in frames[20:23]]
    cfg = bench.tracker_config([], use_lines=False, deterministic=True)
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        row, _ = bench.run_sequence('gap', seq.camera, frames[:20] + blank + frames[23:],
                                    False, cfg, seed=0)
    assert row['frames'] == N_FRAMES and row['tracked'] == N_FRAMES - 3
    assert row['skipped'] == 3 and row['untracked'] == 3
    cells = bench.display_row(row)
    assert cells['ate_cm'].endswith('(3 lost)')
    assert float(cells['ate_cm'].split()[0]) == pytest.approx(row['ate_cm'], rel=1e-2)


def test_cli_runs_print_median_and_spread_and_write_json(tmp_path, capsys):
    out = tmp_path / 'bench'
    rc = cli.main(['bench', 'tracking', *SMALL, '--lines', 'on', '--runs', '2',
                   '--deterministic', '--out', str(out)])
    printed = capsys.readouterr().out
    assert rc == 0
    assert 'deterministic' in printed and 'median over 2 runs' in printed
    for header in ('ATE cm', 'RPE cm/s', 'RPE deg/s', 'loops', 'GBA ms'):
        assert header in printed
    data = json.loads((out / 'results.json').read_text())
    assert data['deterministic'] is True and data['runs_per_row'] == 2
    runs, (summary,) = data['runs'], data['summary']
    assert len(runs) == 2 and runs[0]['ate_cm'] == runs[1]['ate_cm']
    assert summary['runs'] == 2 and summary['ate_cm_min'] == summary['ate_cm_max']
    assert data['tracker']['on']['local_mapping_thread'] is False
    # The written trajectory gives the printed ATE when evaluated on its own.
    gt = SyntheticSequence(noisy(SyntheticConfig('lowtex_lines', 320, 240, N_FRAMES)))
    gt_path = tmp_path / 'gt.txt'
    from mmdslam_ros.evaluation.trajectory import write_tum_trajectory
    write_tum_trajectory(gt_path, gt.stamps, gt.gt_poses)
    est_path = out / 'lowtex_lines' / 'trajectory.txt'
    assert read_tum_trajectory(est_path)[0].shape == (N_FRAMES,)
    assert 100 * ate_from_files(gt_path, est_path).rmse == pytest.approx(summary['ate_cm'],
                                                                         abs=1e-3)


def test_stride_runs_every_kth_frame_against_its_own_ground_truth(tmp_path, capsys):
    out = tmp_path / 'bench'
    rc = cli.main(['bench', 'tracking', '--scenes', 'lowtex_lines', '--tum', '--frames', '90',
                   '--width', '320', '--height', '240', '--lines', 'off', '--deterministic',
                   '--stride', '3', '--out', str(out)])
    assert rc == 0
    assert 'lowtex_lines-stride3' in capsys.readouterr().out
    stamps, poses = read_tum_trajectory(out / 'lowtex_lines-stride3-nolines' / 'trajectory.txt')
    full = SyntheticSequence(noisy(SyntheticConfig('lowtex_lines', 320, 240, 90)))
    np.testing.assert_allclose(stamps, full.stamps[::3])
    # the camera moves three frames' way between two tracked frames, and is followed
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    true_step = np.linalg.norm(np.diff(full.gt_poses[::3, :3, 3], axis=0), axis=1)
    np.testing.assert_allclose(step, true_step, atol=0.01)
    summary, = json.loads((out / 'results.json').read_text())['summary']
    assert summary['frames'] == 30 and summary['ate_cm'] < 1.0


def test_summary_of_runs_is_median_with_min_max():
    ates = [0.31, 0.39, 0.40, 0.41, 0.57]
    rows = [{'sequence': 'room', 'lines': 'on', 'ate_cm': a, 'frames': 300, 'tracked': 300,
             'untracked': 0, 'keyframes': k, 'loops_detected': None}
            for a, k in zip(ates, (30, 31, 30, 30, 32))]
    summary = bench.summarise_runs(rows)
    assert summary['ate_cm'] == pytest.approx(0.40)
    assert (summary['ate_cm_min'], summary['ate_cm_max']) == (0.31, 0.57)
    assert summary['keyframes'] == 30 and summary['frames'] == 300
    cells = bench.display_row(summary)
    assert cells['ate_cm'] == '0.4 (0.31-0.57)'
    assert cells['keyframes'] == '30 (30-32)'
    assert cells['frames'] == '300'  # equal in every run: one value
    assert cells['sequence'] == 'room'
    table = bench.format_rows([summary])
    # a statistic the tracker does not report prints as '-'
    header, _, line = table.splitlines()
    assert line.split()[-5:] == ['-'] * 5


def test_bad_options_are_one_line_errors(capsys):
    for argv, needle in ((['--runs', '0'], '--runs'),
                         (['--set', 'nonsense'], 'KEY=VALUE'),
                         (['--set', 'no_such_field=1'], 'no_such_field'),
                         (['--set', 'local_mapping_thread=maybe'], 'local_mapping_thread'),
                         (['--set', 'use_lines=false'], '--lines'),
                         (['--frames', '-3'], '--frames'),
                         (['--stride', '0'], '--stride')):
        rc = cli.main(['bench', 'tracking', *SMALL, *argv])
        err = capsys.readouterr().err
        assert rc == 2, argv
        assert needle in err and 'Traceback' not in err
    rc = cli.main(['bench', 'tracking', '--scenes', '--tum'])
    assert rc == 2 and 'nothing to run' in capsys.readouterr().err
    rc = cli.main(['bench', 'tracking', '--scenes', 'lowtex_lines', '--tum',
                   '/nonexistent/folder'])
    assert rc == 2 and '/nonexistent/folder' in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        cli.main(['bench', 'tracking', '--scenes', 'no_such_scene'])
    assert exc.value.code == 2
    assert 'no_such_scene' in capsys.readouterr().err


def test_overrides_reach_the_tracker_config():
    cfg = bench.tracker_config(['kf_max_frames=7', 'line_omega = 0.25'], use_lines=False,
                               deterministic=False)
    assert (cfg.keyframes.kf_max_frames == 7 and cfg.ba.line_omega == 0.25
            and cfg.features.use_lines is False)
    assert cfg.ba.local_mapping_thread is True


def test_default_sequences():
    parser = cli.build_parser(('bench', 'tracking'))
    args = parser.parse_args(['bench', 'tracking'])
    sources = bench.selected_sources(args, bench.default_scenes())
    scenes = [what for kind, what in sources if kind == 'synthetic']
    assert scenes[:3] == ['atlanta_room', 'office_boxes', 'lowtex_lines']
    assert (bench.LOOP_SCENE in scenes) == (bench.LOOP_SCENE in SYNTHETIC_SCENES)
    shared = Path(__file__).resolve().parents[2] / 'shared' / 'data' / bench.SHARED_7SCENES
    tum = [what for kind, what in sources if kind == 'tum']
    if not shared.is_dir():
        pytest.skip(f'{shared} is absent (the shared 7-Scenes piece)')
    assert [Path(p).resolve() for p in tum] == [shared.resolve()]
    # explicit options replace the defaults; the old spelling keeps working
    args = parser.parse_args(['bench', 'tracking', '--scenes', '--tum', str(shared)])
    assert bench.selected_sources(args, bench.default_scenes()) == [('tum', str(shared))]


def test_final_global_ba_is_counted_and_keeps_the_trajectory(seq, frames):
    cfg = bench.tracker_config([], use_lines=True, deterministic=True)
    row, (stamps, _) = bench.run_sequence('gba', seq.camera, frames, True, cfg, seed=0,
                                          final_ba=True)
    if row.get('global_ba_count') is None:
        pytest.skip('this tracker has no global BA statistics')
    assert row['global_ba_count'] >= 1 and row['global_ba_ms'] > 0
    assert len(stamps) == N_FRAMES and row['ate_cm'] < 3
    cells = bench.display_row(row)
    assert cells['global_ba_count'] == str(row['global_ba_count'])


def test_the_default_run_ends_as_mmdslam_run_and_no_final_ba_turns_it_off(tmp_path, capsys):
    parser = cli.build_parser(('bench', 'tracking'))
    assert parser.parse_args(['bench', 'tracking']).final_ba is True
    assert parser.parse_args(['bench', 'tracking', '--no-final-ba']).final_ba is False
    summaries = {}
    for flag in ([], ['--no-final-ba']):
        out = tmp_path / ('off' if flag else 'on')
        assert cli.main(['bench', 'tracking', *SMALL, '--lines', 'off', '--deterministic',
                         '--out', str(out), *flag]) == 0
        printed = capsys.readouterr().out
        assert ('no final global BA' in printed) == bool(flag)
        data = json.loads((out / 'results.json').read_text())
        assert data['final_ba'] is (not flag)
        summaries[bool(flag)] = data['summary'][0]
    # The default run did the tracker's global BA (and the dense edges inside it) once;
    # without it, none ran (no loop in 1.5 s) and the trajectory differs.
    assert summaries[False]['global_ba_count'] == 1 and summaries[False]['global_ba_ms'] > 0
    assert summaries[True]['global_ba_count'] == 0
    assert summaries[False]['ate_cm'] != summaries[True]['ate_cm']
