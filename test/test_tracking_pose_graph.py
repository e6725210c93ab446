"""Pose-graph correction of a drifting loop (loop closing, paper §III-A), both backends."""
import numpy as np
import pytest

from mmdslam_ros.evaluation.bench_graph import looped_pose_graph
from mmdslam_ros.geometry import se3_exp, se3_log
from mmdslam_ros.tracking.pose_graph import (
    PoseGraph,
    edge_errors,
    graph_cost,
    isotropic_info,
    optimize_pose_graph,
    se3_exp_batch,
    se3_log_batch,
)


def _position_errors(T, gt):
    return np.linalg.norm(T[:, :3, 3] - gt[:, :3, 3], axis=1)


def test_batched_se3_maps_match_the_reference():
    rng = np.random.default_rng(0)
    xi = rng.normal(0, 0.8, (50, 6))
    xi[0] = 0.0
    xi[1, 3:] = [np.pi - 1e-4, 0, 0]   # near pi: the axis comes from the symmetric part
    T = se3_exp_batch(xi)
    for x, Tk in zip(xi, T):
        np.testing.assert_allclose(Tk, se3_exp(x), atol=1e-12)
    logs = se3_log_batch(T)
    for Tk, lg in zip(T, logs):
        np.testing.assert_allclose(lg, se3_log(Tk), atol=1e-8)


@pytest.mark.parametrize('backend', ['gtsam', 'lm'])
def test_pose_graph_removes_the_drift_of_a_closed_loop(backend):
    gt, graph = looped_pose_graph(120, seed=3)
    before = _position_errors(graph.T_wc, gt)
    T, report = optimize_pose_graph(graph, backend, iterations=30)
    after = _position_errors(T, gt)
    # Biased odometry drifts ~0.5 m around the loop; the loop edges pull it back.
    assert before.max() > 0.3
    assert after.max() < 0.2 * before.max()
    assert report['final_cost'] < 1e-2 * report['initial_cost']
    np.testing.assert_array_equal(T[0], graph.T_wc[0])   # the fixed gauge
    assert report['final_cost'] == pytest.approx(graph_cost(graph, T))


def test_both_backends_reach_the_same_minimum():
    _, graph = looped_pose_graph(80, seed=4)
    T_g, rep_g = optimize_pose_graph(graph, 'gtsam', iterations=50)
    T_l, rep_l = optimize_pose_graph(graph, 'lm', iterations=50)
    assert rep_l['final_cost'] == pytest.approx(rep_g['final_cost'], rel=1e-4)
    np.testing.assert_allclose(T_l[:, :3, 3], T_g[:, :3, 3], atol=1e-4)


def test_a_consistent_graph_does_not_move():
    gt, graph = looped_pose_graph(30, seed=5)
    Z = np.array([np.linalg.inv(gt[i]) @ gt[j] for i, j in zip(graph.edge_i, graph.edge_j)])
    exact = PoseGraph(gt, graph.edge_i, graph.edge_j, Z, graph.info, graph.fixed)
    assert np.abs(edge_errors(exact)).max() < 1e-9
    for backend in ('gtsam', 'lm'):
        T, _ = optimize_pose_graph(exact, backend)
        np.testing.assert_allclose(T, gt, atol=1e-8)


def test_pose_graph_rejects_bad_input():
    T = np.tile(np.eye(4), (3, 1, 1))
    Z = np.tile(np.eye(4), (1, 1, 1))
    with pytest.raises(ValueError, match='fix at least one'):
        PoseGraph(T, [0], [1], Z, isotropic_info(1), np.zeros(3, bool))
    with pytest.raises(ValueError, match='outside'):
        PoseGraph(T, [0], [5], Z, isotropic_info(1), np.ones(3, bool))
    with pytest.raises(ValueError, match='finite'):
        PoseGraph(T, [0], [1], Z * np.nan, isotropic_info(1), np.ones(3, bool))
    graph = PoseGraph(T, [0], [1], Z, isotropic_info(1), np.r_[True, False, False])
    with pytest.raises(ValueError, match='unknown pose-graph backend'):
        optimize_pose_graph(graph, 'g2o')
