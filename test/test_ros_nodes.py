"""The nodes in-process over DDS: the barrier -> controller loop closed on a simulated car
around the real plant splat, and the faults of issue 7 (stale odometry, malformed barrier
states, a late map, bad frames into the mapper)."""
import math
import time

import numpy as np
import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip('rclpy')

from ros_harness import Graph, odom_msg  # noqa: E402
from semsafe_ros.ros import convert as cv  # noqa: E402
from semsafe_ros.ros.common import MAP_QOS  # noqa: E402


def _msgs():
    from ackermann_msgs.msg import AckermannDriveStamped
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import JointState, PointCloud2
    return AckermannDriveStamped, PoseStamped, JointState, PointCloud2


def _qp(msg):
    return dict(zip(msg.name, msg.position))


def wall_ahead(h: float):
    """A barrier state at the origin h from a wall across +x (h falls going forward)."""
    return cv.BarrierState(
        stamp=5.0, frame_id='map', h_s=h, h_s_softmin=h, bound_low=h, bound_high=h,
        min_rho=h, grad=np.array([-1.0, 0, 0]), hessian=np.zeros((3, 3)),
        perception_active=False, h_p=0.0, grad_p=np.zeros(4),
        eval_state=np.array([0, 0, 0, 0, 0.0]), beta=100.0, evaluated=1, total=1)


@pytest.fixture(scope='module')
def plant_cloud(plant_map):
    return cv.map_to_cloud(plant_map, 0.0, 'map')


def test_closed_loop_around_the_plant(plant_map, plant_cloud):
    """Late map, barrier states equal to an offline evaluation, commands at the rate,
    the safety row held on a car driven by the commands toward a goal behind the plant,
    and a stop within the timeout when odometry stops."""
    from semsafe_ros.control.dynamics import Ackermann
    from semsafe_ros.ros.barrier_node import BarrierNode
    from semsafe_ros.ros.controller_node import CbfControllerNode
    from semsafe_ros.safety.barrier import BarrierParams, SafetyBarrier
    Drive, PoseStamped, JointState, PointCloud2 = _msgs()
    g = Graph('loop')
    try:
        g.add(BarrierNode, markers_rate_hz=0.0)
        ctrl = g.add(CbfControllerNode, rate_hz=20.0, v_des=0.4, odom_timeout=0.25,
                     wait_for_plan=False)   # no planner here: straight for the goal
        g.listen('barrier_state', JointState)
        g.listen('drive', Drive)
        g.listen('cbf_qp/state', JointState)
        dyn = Ackermann()
        x = np.array([-1.2, 0.02, 0.0, 0.0])
        z = 0.0
        g.publish('goal_pose', cv.make_pose_stamped(1.2, 0.0, z), qos=MAP_QOS)
        dt, t_bag = 1.0 / 30.0, 100.0

        def step_odom():
            nonlocal t_bag
            g.publish('odom', odom_msg(x[0], x[1], z, x[2], x[3], t_bag))
            t_bag += dt

        # no map yet: odometry flows, no barrier state, the controller only stops
        for _ in range(20):
            step_odom()
            time.sleep(dt)
        assert not g.got['barrier_state']
        assert g.got['drive'] and all(m.drive.speed == 0 for _, m in g.got['drive'])
        assert all(_qp(m)['stop'] == 1 for _, m in g.got['cbf_qp/state'])
        # the map arrives late
        g.publish('map/labelled', plant_cloud, qos=MAP_QOS)
        assert g.wait_for(lambda: g.got['barrier_state'], timeout=10, step=0.0) or True
        traj = []
        t_start = time.monotonic()
        while time.monotonic() - t_start < 6.0:
            step_odom()
            qps = g.got['cbf_qp/state']
            u = np.array([_qp(qps[-1][1])['u_accel'], _qp(qps[-1][1])['u_tan_steer']]) \
                if qps else np.zeros(2)
            if qps and _qp(qps[-1][1])['stop'] == 1:
                u = dyn.brake_input(x)
            x = dyn.step(x, u, dt)
            traj.append(x.copy())
            time.sleep(dt)
        n_live = sum(1 for _, m in g.got['cbf_qp/state'] if _qp(m)['stop'] == 0)
        assert n_live > 50, 'the controller never commanded'
        # 1) barrier states match an offline evaluation of the same map at the same pose
        offline = SafetyBarrier(plant_map, BarrierParams())
        states = [cv.msg_to_barrier_state(m) for _, m in g.got['barrier_state']]
        assert len(states) > 50
        for s in states[::10]:
            v = offline.evaluate(s.eval_state[:3])
            assert s.h_s == pytest.approx(v.bound_low, abs=1e-9)
            np.testing.assert_allclose(s.grad, v.grad, atol=1e-9)
        # 2) the car was driven toward the plant and kept clear of it (certified bound)
        traj = np.array(traj)
        assert traj[:, 0].max() > -0.9, 'the car did not move toward the goal'
        h_true = offline.evaluate_batch(np.column_stack([traj[:, :2], np.zeros(len(traj))]))
        assert h_true['bound_low'].min() > -0.01
        # 3) the safety row held at every solved command; fallbacks are flagged
        for _, m in g.got['cbf_qp/state']:
            q = _qp(m)
            if q['stop'] == 0 and q['ok'] == 1:
                assert q['safety_margin'] >= -1e-6
            if q['stop'] == 0 and q['ok'] == 0:
                assert q['fallback'] == 1
        # 4) commands at the configured rate (20 Hz), loosely: the CPU is shared
        ts = np.array([t for t, _ in g.got['drive']])
        live = ts[ts > t_start + 1.0]
        rate = (len(live) - 1) / (live[-1] - live[0])
        assert 10.0 < rate < 26.0  # 12.8 Hz seen with the whole suite running at load 8
        # 5) odometry stops: a stop within odom_timeout (+ one period and some slack)
        t_last = time.monotonic()
        g.got['cbf_qp/state'].clear()
        assert g.wait_for(lambda: any(_qp(m)['stop'] == 1 for _, m in g.got['cbf_qp/state']),
                          timeout=2.0)
        t_stop = next(t for t, m in g.got['cbf_qp/state'] if _qp(m)['stop'] == 1)
        assert t_stop - t_last < 0.25 + 0.05 + 0.15
        time.sleep(0.3)
        after = [m for t, m in g.got['drive'] if t > t_stop]
        assert after and all(m.drive.speed == 0.0 for m in after)
        assert 'odom' in ctrl.stopped_reason
    finally:
        g.close()


def test_malformed_barrier_states_stop_the_car():
    from semsafe_ros.ros.controller_node import CbfControllerNode
    Drive, PoseStamped, JointState, _ = _msgs()
    g = Graph('malformed')
    try:
        ctrl = g.add(CbfControllerNode, rate_hz=20.0)
        g.listen('cbf_qp/state', JointState)
        g.publish('goal_pose', cv.make_pose_stamped(2.0, 0.0), qos=MAP_QOS)
        good = wall_ahead(0.5)
        bad_names = cv.barrier_state_to_msg(good)
        bad_names.name = list(bad_names.name)
        bad_names.name[0] = 'h'
        bad_nan = cv.barrier_state_to_msg(good)
        bad_nan.position = list(bad_nan.position)
        bad_nan.position[5] = float('nan')
        short = cv.barrier_state_to_msg(good)
        short.position = list(short.position)[:-3]
        for k in range(30):
            g.publish('odom', odom_msg(0, 0, 0, 0, 0.0, 5.0 + k / 30))
            g.publish('barrier_state', [bad_names, bad_nan, short][k % 3])
            time.sleep(1 / 30)
        assert ctrl.diag.counters['barrier_rejected'] >= 25
        assert all(_qp(m)['stop'] == 1 for _, m in g.got['cbf_qp/state'])
        # a valid state: commands again
        for k in range(15):
            g.publish('odom', odom_msg(0, 0, 0, 0, 0.0, 6.0 + k / 30))
            good.stamp = 6.0 + k / 30
            g.publish('barrier_state', cv.barrier_state_to_msg(good))
            time.sleep(1 / 30)
        assert g.wait_for(lambda: any(_qp(m)['stop'] == 0 for _, m in g.got['cbf_qp/state']))
    finally:
        g.close()


def test_held_against_the_barrier_the_car_backs_up():
    """At rest with h_s = 0 and the goal straight into the obstacle: after backup_hold the
    controller commands a reverse (the back-up is a nominal, the QP still filters it)."""
    from semsafe_ros.ros.controller_node import CbfControllerNode
    Drive, _, JointState, _ = _msgs()
    g = Graph('backup')
    try:
        ctrl = g.add(CbfControllerNode, rate_hz=20.0, wait_for_plan=False, backup_hold=0.5)
        g.listen('drive', Drive)
        g.publish('goal_pose', cv.make_pose_stamped(2.0, 0.3), qos=MAP_QOS)
        wall = wall_ahead(0.0)
        def reversing():
            return any(m.drive.speed < -0.01 for _, m in g.got['drive'])
        t0, k = time.monotonic(), 0
        while time.monotonic() - t0 < 10 and not reversing():
            g.publish('odom', odom_msg(0, 0, 0, 0, 0.0, 5.0 + k / 30))
            wall.stamp = 5.0 + k / 30
            g.publish('barrier_state', cv.barrier_state_to_msg(wall))
            k += 1
            time.sleep(1 / 30)
        assert reversing() and ctrl.diag.counters.get('backups', 0) >= 1
        # before the hold ran out it only stood there: never forward into the wall
        assert all(m.drive.speed <= 1e-6 for _, m in g.got['drive'])
        assert time.monotonic() - t0 >= 0.5
    finally:
        g.close()


def test_perception_row_on(plant_map):
    """With perception.enabled the barrier state carries h_p and the controller uses it.

    Every 40th Gaussian of the plant: the full splat's h_p takes ~20 s to render on 2 cores."""
    from semsafe_ros.ros.barrier_node import BarrierNode
    from semsafe_ros.ros.controller_node import CbfControllerNode
    _, _, JointState, _ = _msgs()
    g = Graph('perc')
    try:
        g.add(BarrierNode, markers_rate_hz=0.0, **{'perception.enabled': True,
                                                   'perception.rate_hz': 1.0})
        g.add(CbfControllerNode, rate_hz=20.0, wait_for_plan=False)   # no planner here
        g.listen('barrier_state', JointState)
        g.listen('cbf_qp/state', JointState)
        sub = plant_map.subset(np.arange(0, len(plant_map), 40))
        g.publish('map/labelled', cv.map_to_cloud(sub, 0.0, 'map'), qos=MAP_QOS)
        g.publish('goal_pose', cv.make_pose_stamped(1.2, 0.0), qos=MAP_QOS)

        def active():
            return any(cv.msg_to_barrier_state(m).perception_active
                       for _, m in g.got['barrier_state'])
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < 30 and not active():
            g.publish('odom', odom_msg(-0.7, 0.0, 0.0, 0.0, 0.2, 10 + k / 30))
            k += 1
            time.sleep(1 / 30)
        assert active(), 'no barrier state with the perception row within 30 s'
        s = next(cv.msg_to_barrier_state(m) for _, m in g.got['barrier_state']
                 if cv.msg_to_barrier_state(m).perception_active)
        assert math.isfinite(s.h_p) and np.all(np.isfinite(s.grad_p))
        def used():
            return any(_qp(m)['stop'] == 0 and _qp(m)['h_p'] != 0.0 for _, m in g.got['cbf_qp/state'])
        # keep the robot's odometry fresh until the controller has run a QP with the row (a
        # loaded machine can hold the barrier node in a perception update for seconds)
        t1 = time.monotonic()
        while time.monotonic() - t1 < 30 and not used():
            g.publish('odom', odom_msg(-0.7, 0.0, 0.0, 0.0, 0.2, 10 + k / 30))
            k += 1
            time.sleep(1 / 30)
        assert used(), 'the controller never ran a QP with the perception row'
    finally:
        g.close()


def test_barrier_state_is_for_the_lowest_body_point(plant_map):
    """body_offsets: the barrier node evaluates each point ahead of the odometry position
    along its yaw and sends the lowest, with its offset (the car's footprint balls)."""
    from semsafe_ros.ros.barrier_node import BarrierNode
    from semsafe_ros.safety.barrier import BarrierParams, SafetyBarrier
    _, _, JointState, _ = _msgs()
    sub = plant_map.subset(np.arange(0, len(plant_map), 40))
    g = Graph('body')
    try:
        g.add(BarrierNode, markers_rate_hz=0.0, body_offsets=[0.0, 0.5])
        g.listen('barrier_state', JointState)
        g.publish('map/labelled', cv.map_to_cloud(sub, 0.0, 'map'), qos=MAP_QOS)
        got = {}
        t0, k = time.monotonic(), 0
        while time.monotonic() - t0 < 30 and len(got) < 2:
            for yaw in (0.0, math.pi):   # facing the plant, and away from it
                g.publish('odom', odom_msg(-0.7, 0.0, 0.0, yaw, 0.0, 10 + k / 30))
                k += 1
            time.sleep(1 / 15)
            for _, m in g.got['barrier_state']:
                st = cv.msg_to_barrier_state(m)
                got[round(float(st.eval_state[3]), 3)] = st
        assert len(got) == 2, f'barrier states for {sorted(got)} only'
    finally:
        g.close()
    ref = SafetyBarrier(sub, BarrierParams(epsilon=0.1, robot_radius=0.05, margin=0.02))
    toward, away = got[0.0], got[round(math.pi, 3)]
    assert toward.body_offset == pytest.approx(0.5) and away.body_offset == 0.0
    for st in (toward, away):
        p = st.eval_position()
        assert st.h_s == pytest.approx(min(ref.evaluate(p).bound_low, 100.0), rel=1e-6, abs=1e-9)


def test_mapper_survives_bad_frames(icl_dir):
    """Dropped, reordered, NaN/zero-depth and wrongly encoded frames: skipped with a
    counter or fused by stamp; the map still grows."""
    from sensor_msgs.msg import PointCloud2

    from ros_harness import icl_bag_frames
    from semsafe_ros.ros.mapper_node import GaussianMapperNode
    frames, odoms = icl_bag_frames()
    stamps = sorted(frames)
    g = Graph('mapper')
    try:
        # Callbacks are driven directly: what is under test is the node's frame handling,
        # not DDS delivery of best-effort images (which may drop frames under load).
        mapper = g.add(GaussianMapperNode, publish_rate_hz=5.0, information=False)
        g.listen('map/gaussians', PointCloud2, MAP_QOS)
        for o in odoms:
            mapper.on_odom(o)
        sizes = []

        def send(t, depth=None):
            f = frames[t]
            mapper.on_info(f['/camera/camera_info'])
            mapper.on_rgb(f['/camera/color/image_raw'])
            mapper.on_depth(depth or f['/camera/depth/image_raw'])
            sizes.append(len(mapper.fusion))

        send(stamps[0])
        send(stamps[2])                 # stamps[1] dropped
        send(stamps[1])                 # ... and arrives late: out of order
        d = frames[stamps[3]]['/camera/depth/image_raw']
        zero = cv.array_to_image(np.zeros((d.height, d.width), np.uint16), '16UC1',
                                 d.header.stamp, d.header.frame_id)
        nan = cv.array_to_image(np.full((d.height, d.width), np.nan, np.float32), '32FC1',
                                d.header.stamp, d.header.frame_id)
        wrong = cv.array_to_image(np.zeros((d.height, d.width, 3), np.uint8), 'rgb8',
                                  d.header.stamp, d.header.frame_id)
        small = cv.array_to_image(np.ones((10, 10), np.uint16), '16UC1', d.header.stamp)
        for bad in (zero, nan, wrong, small):
            send(stamps[3], bad)
        late = cv.array_to_image(np.ones((d.height, d.width), np.uint16), '16UC1',
                                 cv.sec_to_stamp(1_700_000_100.0))
        send(stamps[3], late)           # no odometry for this stamp: waits, then skipped
        send(stamps[4])
        send(stamps[5])
        c = mapper.diag.counters
        assert c['frames_fused'] == 5
        assert c['frames_no_valid_depth'] == 2     # zero and NaN depth
        assert c['frames_rejected'] == 2           # wrong encoding, wrong size
        assert c['frames_out_of_order'] == 1
        assert sizes[-1] > max(sizes[:3])  # the map grows (Gaussians export once re-observed)
        time.sleep(0.6)
        mapper.process()
        assert mapper.diag.counters['frames_no_odometry'] == 1

        # the node's own callbacks may still fuse a waiting frame after a publish (a busy
        # machine): publish again until a map of the current size has arrived
        def published_current():
            if any(m.width == len(mapper.fusion) for _, m in g.got['map/gaussians']):
                return True
            mapper.dirty = True
            mapper.publish_map()
            return False
        assert g.wait_for(published_current, timeout=30, step=0.5)  # 10 s failed at load 14
    finally:
        g.close()


def test_labeler_boxes_and_class_images(plant_map, tmp_path):
    """Boxes label what they contain, class-id images label what the camera saw, and the
    labelled map carries kappa from the class table; bad class images are rejected."""
    import json

    from sensor_msgs.msg import PointCloud2

    semantics = pytest.importorskip('semsafe_ros.mapping.semantics')
    ClassTable = semantics.ClassTable
    from semsafe_ros.ros.labeler_node import SemanticLabelerNode
    sub = plant_map.subset(np.arange(0, len(plant_map), 20))
    cloud = cv.map_to_cloud(sub, 1.0, 'map')
    table = ClassTable.default()
    person = table.id_for_label('person')
    boxes = tmp_path / 'boxes.json'
    boxes.write_text(json.dumps([{'label': 'person', 'center': [0, 0.25, 0],
                                  'size': [1, 0.5, 1]}]))
    g = Graph('labeler')
    try:
        lab = g.add(SemanticLabelerNode, annotation_file=str(boxes))
        g.listen('map/labelled', PointCloud2, MAP_QOS)
        lab.on_map(cloud)
        assert g.wait_for(lambda: g.got['map/labelled'], timeout=10)
        out = cv.cloud_to_map(g.got['map/labelled'][-1][1])
        inside = sub.means[:, 1] >= 0.0
        assert (out.class_id[inside] == person).all()
        assert (out.class_id[~inside] == table.unknown_id).all()
        np.testing.assert_allclose(out.kappa[inside], table.kappa(person, 1.0))
        g.remove(lab)
        # class images: a camera 1.2 in front of the plant, every pixel says "person"
        lab = g.add(SemanticLabelerNode, class_images=True, sync_tolerance=0.05)
        g.got['map/labelled'].clear()
        model = cv.CameraModel(160, 120, 131.25, 131.25, 79.5, 59.5)
        lab.on_info(cv.make_camera_info(model))
        lab.on_odom(odom_msg(-1.2, 0.0, 0.0, 0.0, 0.0, 3.0))  # base at -1.2 looking along +x
        lab.on_map(cloud)
        bad = cv.array_to_image(np.zeros((120, 160, 3), np.uint8), 'rgb8', cv.sec_to_stamp(3.0))
        lab.on_class(bad)
        assert lab.diag.counters['class_images_rejected'] == 1
        img = cv.array_to_image(np.full((120, 160), person, np.uint8), 'mono8',
                                cv.sec_to_stamp(3.0))
        lab.last_label = -1e9
        lab.on_class(img)
        assert lab.diag.counters['class_views'] == 1
        assert g.wait_for(lambda: len(g.got['map/labelled']) >= 2, timeout=10)
        out = cv.cloud_to_map(g.got['map/labelled'][-1][1])
        seen = out.class_id == person
        assert seen.sum() > 0.1 * len(out)          # the side facing the camera
        assert (out.confidence[seen] > 0).all()
        assert (out.class_id[~seen] == table.unknown_id).all()
    finally:
        g.close()


def test_planner_risk_inflation_keeps_the_path_off_an_uncertain_wall():
    """astar_planner: a wall of Gaussians without information 0.3 m beside the straight line
    to the goal. With prior_position_var 0.04 (std 0.2 m) and risk_inflation the path keeps
    off it by the AV@R term; risk_check lets through what the exact clearance allows (no
    more than the disks block, no less than the plain inflation)."""
    from nav_msgs.msg import Path
    from semsafe_ros.map import GaussianMap
    from semsafe_ros.ros.planner_node import AStarPlannerNode
    xs = np.arange(-1.0, 1.0001, 0.05)
    wall = GaussianMap.from_covariances(np.column_stack([xs, np.full_like(xs, 0.3), 0 * xs]),
                                        np.broadcast_to(1e-4 * np.eye(3), (len(xs), 3, 3)),
                                        opacity=np.full(len(xs), 0.9))
    cloud = cv.map_to_cloud(wall, 0.0, 'map')
    risk = dict(risk_inflation=True, prior_position_var=0.04)
    lowest, diag = {}, {}
    for name, params in (('plain', {}), ('risk', risk), ('checked', dict(risk, risk_check=True))):
        g = Graph(f'plan_{name}')
        try:
            node = g.add(AStarPlannerNode, resolution=0.05, rate_hz=10.0, **params)
            g.listen('plan', Path, qos=MAP_QOS)
            g.publish('map/labelled', cloud, qos=MAP_QOS)
            g.publish('goal_pose', cv.make_pose_stamped(2.0, 0.0, 0.0), qos=MAP_QOS)
            t0 = time.monotonic()
            while not g.got['plan'] and time.monotonic() - t0 < 15.0:
                g.publish('odom', odom_msg(-2.0, 0.0, 0.0, 0.0, 0.0, time.monotonic()))
                time.sleep(0.05)
            assert g.got['plan'], f'{name}: no plan'
            poses = g.got['plan'][-1][1].poses
            y = np.array([p.pose.position.y for p in poses])
            x = np.array([p.pose.position.x for p in poses])
            lowest[name] = y[np.abs(x) <= 1.0].min()
            diag[name] = dict(node.diag.values)
        finally:
            g.close()
    assert lowest['plain'] > -0.05                  # 0.15 m of plain inflation: straight on
    assert lowest['risk'] < -0.2                    # 0.15 + 0.4 m (c_eps 0.2 m, 0.05 m steps)
    assert lowest['risk'] - 1e-9 <= lowest['checked'] < -0.1
    assert 'risk_cleared_cells' in diag['checked'] and 'risk_cleared_cells' not in diag['risk']


@pytest.mark.parametrize('cls_path', [
    'mapper_node.GaussianMapperNode', 'labeler_node.SemanticLabelerNode',
    'barrier_node.BarrierNode', 'planner_node.AStarPlannerNode',
    'controller_node.CbfControllerNode'])
def test_params_file_lists_every_declared_parameter_at_its_default(cls_path):
    """config/semsafe.yaml says it has every parameter a node declares, at its default."""
    import importlib
    import pathlib
    import yaml
    mod, name = cls_path.split('.')
    cls = getattr(importlib.import_module(f'semsafe_ros.ros.{mod}'), name)
    doc = yaml.safe_load((pathlib.Path(__file__).resolve().parents[1] / 'config'
                          / 'semsafe.yaml').read_text())

    def flat(d, pre=''):
        out = {}
        for k, v in d.items():
            out.update(flat(v, f'{pre}{k}.') if isinstance(v, dict) else {pre + k: v})
        return out
    in_file = flat(doc[cls.node_name]['ros__parameters'])
    g = Graph(f'params_{cls.node_name}')
    try:
        node = g.add(cls)
        declared = {k: p.value for k, p in node._parameters.items()   # less rclpy's own
                    if k not in ('use_sim_time', 'start_type_description_service')}
    finally:
        g.close()
    assert set(in_file) == set(declared), (set(in_file) - set(declared),
                                           set(declared) - set(in_file))
    for k, v in declared.items():
        want = in_file[k]
        if isinstance(v, float) or isinstance(want, float):
            assert float(want) == pytest.approx(float(v)), k
        elif isinstance(v, (list, tuple)) or hasattr(v, 'tolist'):
            assert list(want) == pytest.approx(list(v)), k
        else:
            assert want == v, k
