"""The map floor (evaluation/tsdf_floor.py, `mmdslam run --tsdf-floor`): a TSDF fused at
the ground-truth poses and scored on the run's held-out views.

Open3D is an optional reference: without it the option is refused before any work (that
test always runs); the fusion tests skip where it is not installed.
"""
import json
import sys

import numpy as np
import pytest

from mmdslam_ros.cli import main
from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, write_tum_folder
from mmdslam_ros.evaluation import tsdf_floor
from mmdslam_ros.evaluation.image_metrics import psnr
from mmdslam_ros.pipeline import outputs
from mmdslam_ros.pipeline.render_metrics import add_map_floor

N = 15


@pytest.fixture(scope='module')
def seq():
    return SyntheticSequence(SyntheticConfig(width=160, height=120, n_frames=N, seed=3))


def _open3d():
    o3d, why = tsdf_floor.import_open3d()
    if o3d is None:
        pytest.skip(f'open3d is not installed here ({why}); it is an optional reference: '
                    f'{tsdf_floor.INSTALL_HINT}')
    return o3d


def test_without_open3d_the_floor_is_refused_before_any_work(seq, tmp_path, capsys,
                                                            monkeypatch):
    src = write_tum_folder(seq, tmp_path / 'tum', progress=False)
    monkeypatch.setitem(sys.modules, 'open3d', None)    # `import open3d` raises ImportError
    out = tmp_path / 'out'
    rc = main(['run', str(src), '--out', str(out), '--no-ros', '--tsdf-floor'])
    assert rc == outputs.EXIT_USAGE
    err = capsys.readouterr().err
    assert '--tsdf-floor needs Open3D' in err and 'open3d-cpu==0.20.0' in err
    assert 'Traceback' not in err and not (out / 'results.json').exists()


def test_a_tsdf_fused_at_true_poses_renders_the_views_it_did_not_see(seq):
    o3d = _open3d()
    tsdf = tsdf_floor.TSDFMap(o3d, voxel=0.02)
    f = seq[7]
    blank = tsdf.render(f.camera, f.gt_pose)
    assert blank.shape == f.color.shape and not blank.any()      # nothing fused: black
    for i in range(N):
        if i != 7:
            g = seq[i]
            tsdf.integrate(g.color, g.depth, g.camera, g.gt_pose)
    cast = tsdf.render(f.camera, f.gt_pose)
    mask = f.depth > 0
    assert cast[mask].any(axis=-1).mean() > 0.9                  # the surfaces are hit
    assert psnr(cast, f.color, mask=mask) > 18.0
    # At a pose far from the true one the same volume no longer matches the image.
    T = f.gt_pose.copy()
    T[:3, 3] += T[:3, :3] @ np.array([0.3, 0.0, 0.0])
    assert psnr(tsdf.render(f.camera, T), f.color, mask=mask) < psnr(cast, f.color, mask=mask) - 3


def test_hits_interpolate_the_mesh_as_the_ray_caster_measures_them(seq):
    o3d = _open3d()
    # One triangle: the weights are (1 - u - v, u, v).
    tri, vals = np.array([[0, 1, 2]]), np.array([[1.0], [10.0], [100.0]])
    got = tsdf_floor.interpolate(tri, vals, np.array([0]), np.array([[0.2, 0.3]]))
    assert got[0, 0] == pytest.approx(0.5 * 1 + 0.2 * 10 + 0.3 * 100)
    # On a fused mesh: the vertices interpolated at each hit are the hit point itself.
    tsdf = tsdf_floor.TSDFMap(o3d, voxel=0.04)
    for i in range(0, N, 2):
        g = seq[i]
        tsdf.integrate(g.color, g.depth, g.camera, g.gt_pose)
    scene, triangles, _, positions = tsdf._scene()
    f = seq[5]
    rays = scene.create_rays_pinhole(tsdf._K(f.camera), o3d.core.Tensor(np.linalg.inv(f.gt_pose)),
                                     f.camera.width, f.camera.height)
    hit = scene.cast_rays(rays)
    ids = hit['primitive_ids'].numpy().astype(np.int64)
    ok = ids != scene.INVALID_ID
    r = rays.numpy()
    points = r[..., :3] + hit['t_hit'].numpy()[..., None] * r[..., 3:]
    at = tsdf_floor.interpolate(triangles, positions, np.where(ok, ids, 0),
                                hit['primitive_uvs'].numpy())
    assert ok.mean() > 0.9 and np.abs(at[ok] - points[ok]).max() < 1e-3


def test_the_floor_fuses_all_but_the_held_out_views_and_reports_the_runs_lead(seq, tmp_path):
    o3d = _open3d()
    res = {'frames': N, 'eval_frame_indices': [0, 5, 10], 'psnr_track_db': 30.0,
           'psnr_db': 29.0}
    out = add_map_floor(tmp_path, res, seq, o3d)
    floor = out['map_floor']
    assert floor['frames_fused'] == N - 3 and floor['frames_scored'] == 3
    assert len(floor['tsdf_psnr_per_frame']) == 3 and floor['tsdf_psnr_db'] > 10
    assert floor['psnr_track_minus_floor_db'] == pytest.approx(30.0 - floor['tsdf_psnr_db'])
    assert floor['psnr_gt_minus_floor_db'] == pytest.approx(29.0 - floor['tsdf_psnr_db'])
    assert json.loads((tmp_path / 'results.json').read_text())['map_floor']['frames_fused'] \
        == N - 3
    assert 'map floor (TSDF at ground-truth poses' in outputs.summary_text(out, tmp_path)
    # A run that scored nothing says so instead of a number.
    none = add_map_floor(tmp_path, {'frames': N}, seq, o3d)['map_floor']
    assert 'no held-out views' in none['error']


def test_a_floor_that_fails_is_reported_and_the_run_kept(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError('no memory for the volume')

    monkeypatch.setattr(tsdf_floor, 'map_floor', broken)
    res = {'frames': N, 'eval_frame_indices': [0, 5], 'psnr_track_db': 30.0}
    out = add_map_floor(tmp_path, res, None, None)
    assert 'no memory for the volume' in out['map_floor']['error']
    saved = json.loads((tmp_path / 'results.json').read_text())
    assert saved['psnr_track_db'] == 30.0 and 'TSDF floor failed' in saved['map_floor']['error']
    assert 'TSDF floor failed' in outputs.summary_text(out, tmp_path)
