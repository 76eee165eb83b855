"""Bad inputs into the nodes' callbacks: each one is refused with a log line or turns into a
stop; none ends a node or reaches the car as an unchecked command. The callbacks are
called directly on in-process nodes (no DDS timing), as the executor would call them."""
import numpy as np
import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip('rclpy')

from ros_harness import Graph, odom_msg  # noqa: E402
from semsafe_ros.map.gaussians import GaussianMap  # noqa: E402
from semsafe_ros.ros import convert as cv  # noqa: E402


@pytest.fixture
def graph(request):
    g = Graph(request.node.name.replace('[', '_').replace(']', '').replace('-', '_'))
    yield g
    g.close()


def _state(**kw):
    d = dict(stamp=5.0, frame_id='map', h_s=0.5, h_s_softmin=0.5, bound_low=0.5,
             bound_high=0.5, min_rho=0.5, grad=np.array([-1.0, 0, 0]), hessian=np.zeros((3, 3)),
             perception_active=False, h_p=0.0, grad_p=np.zeros(4),
             eval_state=np.array([0, 0, 0, 0, 0.0]), beta=100.0, evaluated=1, total=1)
    d.update(kw)
    return cv.BarrierState(**d)


def test_controller_stops_on_states_that_are_not_for_this_pose(graph):
    from semsafe_ros.ros.controller_node import CbfControllerNode
    ctrl = graph.add(CbfControllerNode)
    ctrl.on_odom(odom_msg(0.0, 0.0, 0.0, 0.0, 0.0, 5.0))
    ctrl.on_barrier(cv.barrier_state_to_msg(_state()))
    assert ctrl._why_stop() is None                      # a fresh pair: no objection
    # stamped far in the future of the odometry (a clock mix-up) is not "fresh"
    ctrl.on_barrier(cv.barrier_state_to_msg(_state(stamp=5.0 + 1e6)))
    assert 'after the latest odometry' in ctrl._why_stop()
    # evaluated 5 m away: its first-order correction to here would be meaningless
    ctrl.on_barrier(cv.barrier_state_to_msg(_state(eval_state=np.array([5.0, 0, 0, 0, 0]))))
    assert 'evaluated 5.00 m from the robot' in ctrl._why_stop()
    ctrl.control()
    assert ctrl.stopped_reason and 'evaluated' in ctrl.stopped_reason


def test_controller_refuses_messages_in_another_frame(graph):
    from semsafe_ros.ros.controller_node import CbfControllerNode
    ctrl = graph.add(CbfControllerNode)
    ctrl.on_barrier(cv.barrier_state_to_msg(_state(frame_id='odom')))
    assert ctrl.barrier is None and ctrl.diag.counters['barrier_rejected'] == 1
    ctrl.on_goal(cv.make_pose_stamped(1.0, 0.0, frame_id='base_link'))
    assert ctrl.goal is None
    ctrl.on_goal(cv.make_pose_stamped(1.0, 0.0, frame_id=''))   # unset frame: the map frame
    assert ctrl.goal is not None
    ctrl.on_plan(cv.array_to_path(np.array([[0.0, 0, 0], [1.0, 0, 0]]), 0.0, 'odom'))
    assert ctrl.plan is None


def test_parameters_are_read_only_at_runtime(graph):
    from rclpy.parameter import Parameter

    from semsafe_ros.ros.controller_node import CbfControllerNode
    ctrl = graph.add(CbfControllerNode, v_max=0.8)      # a params-file override still works
    assert ctrl._p['v_max'] == 0.8
    res = ctrl.set_parameters([Parameter('v_max', value=0.1)])
    assert not res[0].successful and 'read-only' in res[0].reason
    assert ctrl.get_parameter('v_max').value == 0.8


def test_planner_survives_a_goal_far_off_and_one_in_another_frame(graph, plant_map):
    from semsafe_ros.ros.planner_node import AStarPlannerNode
    pl = graph.add(AStarPlannerNode)
    pl.on_map(cv.map_to_cloud(plant_map.subset(np.arange(0, len(plant_map), 50)), 0.0, 'map'))
    pl.on_odom(odom_msg(-1.0, 0.0, 0.0, 0.0, 0.0, 1.0))
    pl.on_goal(cv.make_pose_stamped(1.0, 0.0, frame_id='base_link'))
    assert pl.goal is None
    pl.on_goal(cv.make_pose_stamped(1e7, 0.0))            # beyond MAX_COORD: refused
    assert pl.goal is None
    pl.on_goal(cv.make_pose_stamped(1e5, 1e5))            # a 14 TiB grid: refused, no crash
    pl.replan()
    assert pl.grid is None
    pl.on_goal(cv.make_pose_stamped(1.0, 0.0))            # a sane goal plans again
    pl.replan()
    grid = pl.grid
    assert grid is not None
    # A new map only hands itself over: the map callback runs on another thread than the
    # replan timer, and clearing the grid there crashed a build in progress (AttributeError
    # on None in the demo). The timer swaps it in.
    pl.on_map(cv.map_to_cloud(plant_map.subset(np.arange(0, len(plant_map), 40)), 0.0, 'map'))
    assert pl.grid is grid and pl.planner is not None
    pl.replan()
    assert pl.grid is not grid and pl.grid is not None


def test_labeler_and_planner_refuse_a_cloud_missing_a_gaussian_field(graph, plant_map):
    from semsafe_ros.ros.labeler_node import SemanticLabelerNode
    from semsafe_ros.ros.planner_node import AStarPlannerNode
    msg = cv.map_to_cloud(plant_map.subset(np.arange(100)), 0.0, 'map')
    msg.fields = [f for f in msg.fields if f.name != 'rot_3']
    pl, lab = graph.add(AStarPlannerNode), graph.add(SemanticLabelerNode)
    pl.on_map(msg)                                       # was a KeyError out of the callback
    lab.on_map(msg)
    assert pl._new_map is None and lab.gmap is None and lab.diag.counters['maps_rejected'] == 1


def test_barrier_node_builds_after_an_empty_map_and_refuses_far_queries(graph, plant_map):
    from semsafe_ros.ros.barrier_node import BarrierNode
    b = graph.add(BarrierNode)
    b.process_map(cv.map_to_cloud(GaussianMap.empty(), 0.0, 'map'))
    assert b.current.barrier is not None and b.current.barrier.total == 0
    wall = plant_map.subset(np.arange(0, len(plant_map), 20))
    for _ in range(3):    # every later map used to be refused after an empty one
        b.process_map(cv.map_to_cloud(wall, 0.0, 'map'))
        assert b.current.barrier.total > 0
    with pytest.raises(ValueError, match='overflow'):
        b.current.barrier.evaluate(np.array([1e200, 0.0, 0.0]))
    # an evaluation that fails in the node: no state sent (the controller's watchdog stops
    # the car), the node keeps answering
    sent = []
    b.pub_state.publish = sent.append
    b.on_odom(odom_msg(0.0, 0.0, 0.0, 0.0, 0.0, 1.0))
    assert len(sent) == 1

    def broken(p):
        raise ValueError('broken map numbers')
    b.current.barrier.evaluate = broken
    b.on_odom(odom_msg(0.0, 0.0, 0.0, 0.0, 0.0, 1.1))
    assert len(sent) == 1 and b.diag.counters['evaluations_failed'] == 1


def test_mapper_refuses_a_camera_info_that_is_not_a_camera(graph):
    from semsafe_ros.ros.mapper_node import GaussianMapperNode
    m = graph.add(GaussianMapperNode)
    info = cv.make_camera_info(cv.CameraModel(320, 240, 262.5, 262.5, 159.5, 119.5))
    m.on_info(info)
    good = m.camera
    info.k[0] = info.k[4] = 1e-300
    m.on_info(info)
    assert m.camera is good and m.diag.counters['camera_info_rejected'] == 1


def test_odometry_history_after_the_clock_goes_back():
    from semsafe_ros.ros.common import OdomHistory
    h = OdomHistory(keep=60, jump_back=2.0)
    for k in range(100):
        assert not h.add(100.0 + k / 30, k)
    assert len(h) <= 60 and h.t[-1] == pytest.approx(100 + 99 / 30)   # the newest kept
    assert not h.add(h.t[-1] - 1.0, 'late')       # a late sample inside the window: kept
    assert 'late' in h.T
    assert h.add(5.0, 'restart')                  # the clock went back: the old ones go
    assert h.t == [5.0] and h.T == ['restart']
    for k in range(1, 80):
        h.add(5.0 + k / 30, k)
    assert h.t[-1] == pytest.approx(5 + 79 / 30) and len(h) <= 60


def test_odometry_history_nearest_sample():
    from semsafe_ros.ros.common import OdomHistory
    h = OdomHistory()
    for t in (1.0, 2.0, 4.0):
        h.add(t, t)
    assert [h.nearest(q) for q in (-5.0, 1.4, 1.5, 1.6, 3.0, 3.9, 9.0)] == [0, 0, 0, 1, 1, 2, 2]


def test_class_table_with_broken_yaml_says_where(tmp_path):
    from semsafe_ros.mapping.semantics import ClassTable
    p = tmp_path / 'classes.yaml'
    p.write_text('classes:\n  - {id: 0, name: wall\n')
    with pytest.raises(ValueError, match=r'not valid YAML \(line \d+'):
        ClassTable.from_yaml(str(p))


def test_controller_holds_at_rest_until_the_first_plan(graph):
    """With a goal but no plan yet the straight line to the goal is not a path (the demo's
    car drove into the table the path goes round); with the plan it drives."""
    from semsafe_ros.ros.controller_node import CbfControllerNode
    ctrl = graph.add(CbfControllerNode)
    sent = []
    ctrl.pub_cmd.publish = sent.append
    ctrl.on_goal(cv.make_pose_stamped(2.0, 0.0))
    for k in range(3):
        ctrl.on_odom(odom_msg(0.0, 0.0, 0.0, 0.0, 0.0, 5.0 + 0.05 * k))
        ctrl.on_barrier(cv.barrier_state_to_msg(_state(stamp=5.0 + 0.05 * k)))
        ctrl.control()
    assert ctrl.stopped_reason is None                      # commanding, not a fault stop
    assert all(abs(m.drive.speed) < 1e-6 for m in sent[-3:])   # rest (to solver tolerance)
    ctrl.on_plan(cv.array_to_path(np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]]), 0.0))
    ctrl.control()
    assert sent[-1].drive.speed > 0.01
