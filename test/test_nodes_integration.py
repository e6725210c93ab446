"""Tracker + mapper nodes + bag replay on one executor, over loopback DDS (in-process).

A 40-frame noisy synthetic sequence (320x240) goes through the real nodes. Checked:
every keyframe bundle the tracker made arrives whole at the mapper; pose, odometry,
path and line-marker messages are well formed; `~/save_map` writes a PLY through a
service client; the trajectory and the renders beat trivial baselines (see the
thresholds' comments).
"""
import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rclpy')

from mmdslam_ros.datasets.bag import write_bag  # noqa: E402
from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence, noisy  # noqa
from mmdslam_ros.mapping.config import MapperConfig  # noqa: E402
from mmdslam_ros.nodes import keyframe_topics  # noqa: E402
from mmdslam_ros.nodes.messages import pose_to_matrix, stamp_to_ns  # noqa: E402
from mmdslam_ros.pipeline.in_process import InProcessSlam, wait_for_pipeline  # noqa: E402
from mmdslam_ros.pipeline.outputs import write_outputs  # noqa: E402
from mmdslam_ros.tracking.config import TrackerConfig  # noqa: E402

N_FRAMES = 40


@pytest.fixture(scope='module', params=[True, False], ids=['core-process', 'core-in-node'])
def run(request, tmp_path_factory):
    """Run the whole system once, the tracker's core in its own process or in the node's;
    return what the probe saw and the nodes' results."""
    import torch
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Odometry, Path
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2
    from std_msgs.msg import String
    from std_srvs.srv import Trigger
    from visualization_msgs.msg import MarkerArray

    from mmdslam_ros.nodes.common import reliable_qos
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp('integration')
    # 10 Hz: 40 frames span 4 s of the hand-held path (~0.2 m RMS spread), enough motion
    # for the ATE to mean something.
    seq = SyntheticSequence(noisy(SyntheticConfig(width=320, height=240, n_frames=N_FRAMES,
                                                  fps=10.0)))
    bag = tmp / 'bag'
    write_bag(seq, bag, progress=False)
    seen = {k: [] for k in ('pose', 'odom', 'path', 'lines', 'state', 'render', 'stats')}
    bundles = []
    lock = threading.Lock()
    asm = keyframe_topics.BundleAssembler(timeout_s=30.0)

    def keep(key):
        def cb(msg):
            with lock:
                seen[key].append(msg)
        return cb

    def part(name):
        def cb(msg):
            with lock:
                kf = asm.add(name, msg, time.monotonic())
                if kf is not None:
                    bundles.append(kf)
        return cb

    mapper_cfg = MapperConfig(iterations_per_keyframe=20, keyframe_budget_s=0.0)  # count its
    with InProcessSlam(TrackerConfig(), mapper_cfg,
                       {'sensor_qos': False, 'max_pending_frames': 1000, 'queue_size': 100,
                        'publish_map_every_n': 5, 'output_dir': str(tmp / 'tracker'),
                        'tracker_process': request.param},
                       {'output_dir': str(tmp / 'mapper'), 'train_when_idle': False,
                        'render_rate_hz': 5.0, 'save_on_shutdown': False}) as slam:
        probe = slam.create_node('probe')
        q = reliable_qos(100)
        for topic, cls, key in (('/tracker/pose', PoseStamped, 'pose'),
                                ('/tracker/odom', Odometry, 'odom'),
                                ('/tracker/path', Path, 'path'),
                                ('/tracker/lines', MarkerArray, 'lines'),
                                ('/tracker/state', String, 'state'),
                                ('/mapper/render', Image, 'render'),
                                ('/mapper/stats', String, 'stats')):
            probe.create_subscription(cls, topic, keep(key), q)
        for name, cls in (('color', Image), ('depth', Image), ('camera_info', CameraInfo),
                          ('pose', PoseStamped), ('points', PointCloud2),
                          ('lines', PointCloud2)):
            probe.create_subscription(cls, f'/keyframe/{name}', part(name), q)
        tn, mn = slam.tracker_node, slam.mapper_node
        replayer = slam.replay(bag, rate=0.0)
        wait_for_pipeline(tn, mn, replayer, N_FRAMES, timeout_s=300.0)
        tn.tracker.close()
        tn.publish_keyframe_path()
        tn.publish_map()
        assert mn.wait_idle(60.0)
        responses = {}
        for name in ('mapper', 'tracker'):
            client = probe.create_client(Trigger, f'/{name}/save_map')
            assert client.wait_for_service(timeout_sec=10.0)
            future = client.call_async(Trigger.Request())
            end = time.monotonic() + 60.0
            while not future.done() and time.monotonic() < end:
                time.sleep(0.05)
            responses[name] = future.result()
        time.sleep(0.5)          # let the last ~/state, ~/stats and renders arrive
        stamps, poses = tn.tracker.trajectory()
        kf_stamps = [t for t, _ in tn.tracker.keyframe_poses().values()]
        results = write_outputs(tmp / 'out', seq, N_FRAMES, stamps, poses, kf_stamps,
                                mn.mapper, {'wall_s': 1.0, 'mode': 'test'})
        with lock:
            out = {'seen': {k: list(v) for k, v in seen.items()}, 'bundles': list(bundles),
                   'keyframes_sent': tn.counts['keyframes_sent'],
                   'tracker_keyframes': tn.tracker.stats['keyframes'],
                   'tracker_stats': dict(tn.tracker.stats),
                   'mapper_bundles': mn.counts['bundles_received'],
                   'mapper_added': mn.counts['keyframes_added'],
                   'assembler': mn.assembler.counters, 'service': responses,
                   'results': results, 'seq': seq, 'stamps': stamps, 'poses': poses,
                   'tmp': tmp, 'core': type(tn.tracker).__name__,
                   'core_process': request.param}
    return out


def test_the_core_runs_where_the_parameter_says(run):
    assert run['core'] == ('TrackerProcess' if run['core_process'] else 'Tracker')


def test_every_keyframe_bundle_arrives_whole(run):
    made = run['tracker_keyframes']
    assert made >= 3, 'the tracker should make several keyframes in 40 frames'
    assert run['keyframes_sent'] == made
    assert run['mapper_bundles'] == made == run['mapper_added']
    assert len(run['bundles']) == made       # an independent subscriber sees them all too
    a = run['assembler']
    assert a.timed_out == 0 and a.malformed == 0
    ids = sorted(kf.id for kf in run['bundles'])
    assert len(set(ids)) == made
    for kf in run['bundles']:
        assert kf.color.shape == (240, 320, 3) and kf.depth.shape == (240, 320)
        assert len(kf.points_w) > 0 and np.isfinite(kf.points_w).all()


def test_queued_frames_are_prefetched_and_every_frame_tracked(run):
    # The bag is replayed as fast as it is read, so frames queue behind the one being
    # tracked: the node hands the next one to the tracker to extract ahead.
    stats = run['tracker_stats']
    assert stats['prefetched'] > N_FRAMES // 2, stats
    assert stats['frames'] == N_FRAMES and stats['skipped'] == 0 and stats['lost'] == 0
    assert len(run['stamps']) == N_FRAMES
    np.testing.assert_allclose(run['stamps'], run['seq'].stamps[:N_FRAMES], atol=1e-6)


def test_pose_odometry_path_and_lines_are_well_formed(run):
    seen = run['seen']
    state = json.loads(seen['state'][-1].data)
    assert len(seen['pose']) >= N_FRAMES - 2, state
    assert all(m.header.frame_id == 'map' for m in seen['pose'])
    stamps = [stamp_to_ns(m.header.stamp) for m in seen['pose']]
    assert stamps == sorted(stamps)
    for m in seen['pose'][:5]:
        T = pose_to_matrix(m.pose)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert all(o.child_frame_id == 'camera_color_optical_frame' for o in seen['odom'])
    path = seen['path'][-1]
    assert path.header.frame_id == 'map' and len(path.poses) == len(run['stamps'])
    markers = seen['lines'][-1].markers
    assert len(markers) == 1 and markers[0].type == markers[0].LINE_LIST
    assert len(markers[0].points) % 2 == 0 and len(markers[0].points) >= 2
    assert len(markers[0].colors) == len(markers[0].points)
    assert state['counts']['frames_tracked'] == N_FRAMES
    assert state['counts']['keyframes_sent'] == run['keyframes_sent']


def test_mapper_publishes_renders_and_stats(run):
    assert run['seen']['render'], 'no ~/render image'
    img = run['seen']['render'][-1]
    assert (img.width, img.height, img.encoding) == (320, 240, 'rgb8')
    stats = json.loads(run['seen']['stats'][-1].data)
    assert stats['counts']['bundles_received'] == run['keyframes_sent']
    assert stats['mapper']['n_gaussians'] > 0


def test_save_map_services_write_the_ply_and_the_trajectory(run):
    response = run['service']['mapper']
    assert response.success, response.message
    path = run['tmp'] / 'mapper' / 'map.ply'
    assert response.message == str(path)
    # The header holds comments (colour model, one exposure line per keyframe) first.
    head = path.read_bytes().split(b'end_header', 1)[0]
    assert head.startswith(b'ply') and b'element vertex' in head
    response = run['service']['tracker']
    assert response.success, response.message
    traj, lines = (Path(p) for p in response.message.split())
    rows = [r for r in traj.read_text().splitlines() if r and not r.startswith('#')]
    assert len(rows) == len(run['stamps']) and len(rows[0].split()) == 8
    segs = np.loadtxt(lines, ndmin=2)
    assert segs.shape[1] == 6 and len(segs) >= 1


def test_trajectory_and_renders_beat_trivial_baselines(run):
    seq, res = run['seq'], run['results']
    assert res['sequence'] == seq.config.scene   # SyntheticSequence has no .name
    gt = seq.gt_poses[:N_FRAMES, :3, 3]
    # Standing still at the mean position: the ATE a tracker that learnt nothing would get.
    still = float(np.sqrt(np.mean(np.sum((gt - gt.mean(axis=0)) ** 2, axis=1))))
    assert still > 0.1
    # The plain-Python tracker reaches a few mm here; 3 cm leaves room for the thread
    # timing of local BA under DDS while still failing a tracker that drifts or jumps.
    assert res['ate_rmse_m'] < 0.03, res['ate']
    assert res['ate_rmse_m'] < 0.2 * still, (res['ate_rmse_m'], still)
    # A render must explain the view better than the image's own mean colour: that
    # flat image scores ~10-12 dB on these textured rooms; a trained map is far above.
    flat = []
    from mmdslam_ros.evaluation.image_metrics import psnr
    for i in range(0, N_FRAMES, 5):
        f = seq[i]
        mean = np.broadcast_to(f.color.reshape(-1, 3).mean(axis=0).astype(np.uint8),
                               f.color.shape)
        flat.append(psnr(np.ascontiguousarray(mean), f.color, mask=f.depth > 0))
    assert res['eval_frames'] >= 4
    assert res['psnr_db'] > float(np.mean(flat)) + 4.0, (res['psnr_db'], np.mean(flat))
    assert res['psnr_db'] > 16.0
    for name in ('trajectory.txt', 'map.ply', 'results.json', 'trajectory.png',
                 'renders.png'):
        assert (run['tmp'] / 'out' / name).is_file(), name


def test_map_topics_are_built_only_for_subscribers():
    """~/path, ~/lines and ~/map_points cost tens of ms on a large map: none without a
    subscriber, and only the subscribed one with one."""
    from visualization_msgs.msg import MarkerArray

    from mmdslam_ros.nodes.common import reliable_qos

    class Core:                       # the calls publish_map makes, counted
        def __init__(self):
            self.calls = []

        def trajectory(self):
            self.calls.append('trajectory')
            return np.array([1.0]), np.eye(4)[None]

        def line_map(self):
            self.calls.append('line_map')
            return np.zeros((2, 2, 3))

        def map_points(self):
            self.calls.append('map_points')
            return np.zeros((3, 3))
    got = []
    with InProcessSlam(TrackerConfig(), MapperConfig(), with_mapper=False) as slam:
        tn = slam.tracker_node
        tn.tracker = core = Core()
        tn.publish_map(1.0)
        assert core.calls == []
        probe = slam.create_node('probe')
        probe.create_subscription(MarkerArray, '/tracker/lines', got.append, reliable_qos(10))
        end = time.monotonic() + 10.0
        while tn.pub_lines.get_subscription_count() == 0 and time.monotonic() < end:
            time.sleep(0.05)
        tn.publish_map(1.0)
        assert core.calls == ['line_map']
        end = time.monotonic() + 10.0
        while not got and time.monotonic() < end:
            time.sleep(0.05)
        tn.tracker = None
    assert len(got) == 1 and len(got[0].markers[0].points) == 4
