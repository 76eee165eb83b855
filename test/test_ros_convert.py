"""Message <-> array conversions and the barrier-state encoding (no DDS needed)."""
import math

import numpy as np
import pytest

cv = pytest.importorskip('semsafe_ros.ros.convert')


@pytest.mark.parametrize('enc,dtype,shape', [
    ('rgb8', np.uint8, (5, 7, 3)), ('bgr8', np.uint8, (5, 7, 3)), ('mono8', np.uint8, (5, 7)),
    ('mono16', np.uint16, (5, 7)), ('16UC1', np.uint16, (5, 7)),
    ('32FC1', np.float32, (5, 7))])
def test_image_round_trip(enc, dtype, shape):
    rng = np.random.default_rng(0)
    a = (rng.random(shape) * 200).astype(dtype)
    msg = cv.array_to_image(a, enc, 1.5, 'cam')
    assert msg.step == shape[1] * (3 if len(shape) == 3 else 1) * np.dtype(dtype).itemsize
    np.testing.assert_array_equal(cv.image_to_array(msg), a)


def test_image_padded_rows_and_big_endian():
    a = np.arange(12, dtype=np.uint16).reshape(3, 4)
    msg = cv.array_to_image(a, '16UC1')
    rows = a.astype('>u2').tobytes()
    padded = b''.join(rows[r * 8:(r + 1) * 8] + b'\0\0\0\0' for r in range(3))
    msg.data, msg.step, msg.is_bigendian = padded, 12, 1
    np.testing.assert_array_equal(cv.image_to_array(msg), a)


def test_image_errors_are_clear():
    a = np.zeros((4, 4), np.uint16)
    msg = cv.array_to_image(a, '16UC1')
    msg.encoding = 'yuv422'
    with pytest.raises(ValueError, match='unsupported image encoding'):
        cv.image_to_array(msg)
    msg = cv.array_to_image(a, '16UC1')
    msg.data = bytes(msg.data)[:10]
    with pytest.raises(ValueError, match='bytes, expected'):
        cv.image_to_array(msg)
    rgb = cv.array_to_image(np.zeros((4, 4, 3), np.uint8), 'rgb8')
    with pytest.raises(ValueError, match='not accepted'):
        cv.image_to_depth_m(rgb)          # a colour image on the depth topic
    with pytest.raises(ValueError, match='does not fit'):
        cv.array_to_image(np.zeros((4, 4)), 'rgb8')


def test_depth_units_and_invalid_pixels():
    mm = np.array([[0, 1000], [2500, 65535]], np.uint16)
    d, bad = cv.image_to_depth_m(cv.array_to_image(mm, '16UC1'))
    assert np.isnan(d[0, 0]) and d[0, 1] == pytest.approx(1.0) and d[1, 0] == pytest.approx(2.5)
    assert bad == pytest.approx(0.25)
    m = np.array([[np.nan, -1.0], [np.inf, 2.0]], np.float32)
    d, bad = cv.image_to_depth_m(cv.array_to_image(m, '32FC1'))
    assert np.isnan(d[:, 0]).all() and np.isnan(d[0, 1]) and d[1, 1] == 2.0 and bad == 0.75


def test_bgr_becomes_rgb():
    a = np.zeros((2, 2, 3), np.uint8)
    a[..., 0] = 10  # blue in bgr8
    rgb = cv.image_to_rgb(cv.array_to_image(a, 'bgr8'))
    assert (rgb[..., 2] == 10).all() and (rgb[..., 0] == 0).all()


def test_camera_info_round_trip_and_checks():
    model = cv.CameraModel(320, 240, 262.5, 262.5, 159.5, 119.5)
    msg = cv.make_camera_info(model)
    assert cv.camera_info_to_model(msg) == model
    cam = cv.to_pinhole(model)
    assert (cam.fx, cam.cy, cam.width) == (262.5, 119.5, 320)
    msg.d = [0.1, 0, 0, 0, 0]
    with pytest.raises(ValueError, match='distortion'):
        cv.camera_info_to_model(msg)
    msg = cv.make_camera_info(model)
    msg.k[0] = float('nan')
    with pytest.raises(ValueError, match='finite'):
        cv.camera_info_to_model(msg)
    # finite and positive, but not a camera: points would land kilometres away
    for i, v, what in ((0, 1e-300, 'focal'), (4, 1e-6, 'focal'), (0, 1e9, 'focal'),
                       (2, 1e300, 'principal point'), (5, -1e4, 'principal point')):
        msg = cv.make_camera_info(model)
        msg.k[i] = v
        with pytest.raises(ValueError, match=what):
            cv.camera_info_to_model(msg)


@pytest.mark.parametrize('coord', [2e6, -1e200])
def test_poses_far_from_the_origin_are_refused(coord):
    T = np.eye(4)
    T[0, 3] = coord
    with pytest.raises(ValueError, match='beyond'):
        cv.odometry_to_state(cv.make_odometry(T, 0.0, 0.0, 0.0))
    goal = cv.PoseStamped()
    goal.pose.position.y = coord
    with pytest.raises(ValueError, match='beyond'):
        cv.pose_to_xyz_yaw(goal)
    with pytest.raises(ValueError, match='beyond'):
        cv.path_to_array(cv.array_to_path(np.array([[0.0, 0, 0], [coord, 0, 0]]), 0.0))
    T[0, 3] = 9e5   # within 1000 km: still a pose
    assert cv.odometry_to_state(cv.make_odometry(T, 0.0, 0.0, 0.0)).x == 9e5


def test_odometry_state_and_yaw():
    yaw = 0.7
    T = np.eye(4)
    T[:3, :3] = [[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]]
    T[:3, 3] = [1, 2, 3]
    s = cv.odometry_to_state(cv.make_odometry(T, 0.4, 0.1, 12.25))
    assert (s.x, s.y, s.z) == (1, 2, 3) and s.yaw == pytest.approx(yaw)
    assert s.v == pytest.approx(0.4) and s.stamp == pytest.approx(12.25)
    np.testing.assert_allclose(s.pose, T, atol=1e-12)
    bad = cv.make_odometry(T, float('nan'), 0.0, 1.0)
    with pytest.raises(ValueError, match='non-finite'):
        cv.odometry_to_state(bad)


def test_path_round_trip():
    pts = np.array([[0, 0, 0.1], [1, 0, 0.1], [1, 1, 0.1]], float)
    np.testing.assert_allclose(cv.path_to_array(cv.array_to_path(pts, 3.0)), pts)
    msg = cv.array_to_path(pts, 3.0)
    msg.poses[1].pose.position.x = float('inf')
    with pytest.raises(ValueError):
        cv.path_to_array(msg)


def test_map_cloud_round_trip(plant_map):
    sub = plant_map.subset(np.arange(0, len(plant_map), 7))
    sub.kappa = np.linspace(0.5, 1.5, len(sub))
    sub.class_id = (np.arange(len(sub)) % 5).astype(np.int32)
    msg = cv.map_to_cloud(sub, 2.0, 'map')
    assert msg.width == len(sub) and msg.row_step == msg.point_step * len(sub)
    back = cv.cloud_to_map(msg)
    np.testing.assert_allclose(back.means, sub.means, atol=1e-6)
    np.testing.assert_allclose(back.kappa, sub.kappa, rtol=1e-6)
    np.testing.assert_array_equal(back.class_id, sub.class_id)
    fields = list(msg.fields)
    for gone in ('opacity', 'f_dc_1', 'rot_3', 'scale_2'):   # any Gaussian field, not only the first
        msg.fields = [f for f in fields if f.name != gone]
        with pytest.raises(ValueError, match=f'missing fields.*{gone}'):
            cv.cloud_to_map(msg)


def _state(**kw):
    d = dict(stamp=5.0, frame_id='map', h_s=0.3, h_s_softmin=0.31, bound_low=0.3,
             bound_high=0.31, min_rho=0.35, grad=np.array([0.1, -0.2, 0.3]),
             hessian=np.array([[1.0, 0.2, 0.0], [0.2, 2.0, 0.1], [0.0, 0.1, 3.0]]),
             perception_active=True, h_p=-0.02, grad_p=np.array([0.1, 0.2, 0.0, 0.4]),
             eval_state=np.array([1.0, 2.0, 0.1, 0.3, 0.5]), beta=200.0, evaluated=12,
             total=100, eval_ms=0.7)
    d.update(kw)
    return cv.BarrierState(**d)


def test_barrier_state_round_trip():
    s = _state()
    msg = cv.barrier_state_to_msg(s)
    assert list(msg.name) == list(cv.BARRIER_STATE_NAMES)
    back = cv.msg_to_barrier_state(msg)
    for k in ('h_s', 'bound_low', 'bound_high', 'min_rho', 'h_p', 'beta', 'stamp'):
        assert getattr(back, k) == pytest.approx(getattr(s, k))
    np.testing.assert_allclose(back.hessian, s.hessian)
    np.testing.assert_allclose(back.grad_p, s.grad_p)
    assert back.perception_active and back.evaluated == 12 and back.total == 100
    off = cv.msg_to_barrier_state(cv.barrier_state_to_msg(_state(perception_active=False)))
    assert not off.perception_active and off.h_p == 0.0


def test_barrier_state_body_offset_round_trip_and_states_recorded_before_it():
    """body_offset travels; a state with the names before it (a recorded bag) decodes with
    the base point, and the correction is about the body point it was evaluated at."""
    s = _state(body_offset=0.44, eval_state=np.array([1.0, 2.0, 0.25, math.pi / 2, 0.3]))
    back = cv.msg_to_barrier_state(cv.barrier_state_to_msg(s))
    assert back.body_offset == pytest.approx(0.44)
    np.testing.assert_allclose(back.eval_position(), [1.0, 2.44, 0.25], atol=1e-12)
    h, _, _ = back.corrected(back.eval_position())
    assert h == pytest.approx(s.h_s)
    old = cv.barrier_state_to_msg(_state())
    old.name, old.position = list(old.name)[:-7], list(old.position)[:-7]
    assert old.name == list(cv.BARRIER_STATE_NAMES_BEFORE_BODY)
    legacy = cv.msg_to_barrier_state(old)
    assert legacy.body_offset == 0.0 and legacy.h_s == pytest.approx(_state().h_s)
    assert legacy.hessian_mean is None


def test_barrier_state_mean_hessian_round_trip_and_states_recorded_before_it():
    hm = np.array([[0.5, 0.1, 0.0], [0.1, 0.4, 0.0], [0.0, 0.0, 0.2]])
    back = cv.msg_to_barrier_state(cv.barrier_state_to_msg(_state(hessian_mean=hm)))
    np.testing.assert_allclose(back.hessian_mean, hm)
    # none given: the full Hessian is sent in its place (a retry with it changes nothing)
    np.testing.assert_allclose(
        cv.msg_to_barrier_state(cv.barrier_state_to_msg(_state())).hessian_mean,
        _state().hessian)
    old = cv.barrier_state_to_msg(_state(body_offset=0.2, hessian_mean=hm))
    old.name, old.position = list(old.name)[:-6], list(old.position)[:-6]
    assert old.name == list(cv.BARRIER_STATE_NAMES_BEFORE_MEAN_HESSIAN)
    legacy = cv.msg_to_barrier_state(old)
    assert legacy.hessian_mean is None and legacy.body_offset == pytest.approx(0.2)


@pytest.mark.parametrize('damage,match', [
    (lambda m: m.name.pop(), 'names'),
    (lambda m: m.name.reverse(), 'order'),
    (lambda m: m.position.pop(), 'values for'),
    (lambda m: m.position.__setitem__(0, float('nan')), 'non-finite'),
    (lambda m: m.velocity.append(1.0), 'velocity'),
    (lambda m: m.position.__setitem__(2, 5.0), 'interval'),
])
def test_malformed_barrier_state_rejected(damage, match):
    msg = cv.barrier_state_to_msg(_state())
    msg.name, msg.position = list(msg.name), list(msg.position)
    damage(msg)
    with pytest.raises(ValueError, match=match):
        cv.msg_to_barrier_state(msg)


def test_non_finite_state_is_not_encoded():
    with pytest.raises(ValueError, match='non-finite'):
        cv.barrier_state_to_msg(_state(h_s=float('inf')))


def test_first_order_correction_against_the_real_barrier(plant_map):
    from semsafe_ros.safety.barrier import BarrierParams, SafetyBarrier
    sb = SafetyBarrier(plant_map, BarrierParams(beta=60.0))
    p0 = np.array([0.45, 0.1, 0.3])
    v = sb.evaluate(p0)
    s = _state(h_s=v.h_s, grad=v.grad, hessian=v.hessian,
               eval_state=np.array([*p0, 0.0, 0.0]))
    errs = []
    for step in (0.02, 0.01, 0.005):
        dp = step * np.array([0.6, -0.8, 0.0])
        h_corr, g_corr, _ = s.corrected(p0 + dp)
        exact = sb.evaluate(p0 + dp)
        errs.append(abs(h_corr - exact.h_s))
        # the correction beats the stale value
        assert abs(h_corr - exact.h_s) <= abs(v.h_s - exact.h_s) + 1e-12
    # second-order Taylor: the error falls faster than the step (about step^3)
    assert errs[2] < errs[0] / 3


def test_command_builders():
    msg = cv.make_ackermann(0.2, 0.5, 1.0)
    assert msg.drive.steering_angle == pytest.approx(0.2) and msg.drive.speed == 0.5
    tw = cv.make_twist(0.5, 0.1)
    assert tw.twist.linear.x == 0.5 and tw.twist.angular.z == pytest.approx(0.1)
    with pytest.raises(ValueError):
        cv.make_ackermann(float('nan'), 0.0)
    with pytest.raises(ValueError):
        cv.make_twist(0.0, float('inf'))


def test_foxglove_layout_plots_the_named_fields():
    """The layout plots JointState entries by index: they must be the ones its labels name."""
    import json
    import pathlib
    import re
    from semsafe_ros.ros.controller_node import QP_STATE_NAMES
    layout = json.loads((pathlib.Path(__file__).resolve().parents[1] / 'config' /
                         'foxglove_layout.json').read_text())
    names = {'/barrier_state': cv.BARRIER_STATE_NAMES, '/cbf_qp/state': QP_STATE_NAMES}
    checked = 0
    for pid, cfg in layout['configById'].items():
        for p in cfg.get('paths', []):
            topic, idx = re.fullmatch(r'(/[\w/]+)\.position\[(\d+)\]', p['value']).groups()
            assert names[topic][int(idx)] == p['label'].replace(' ', '_'), (pid, p)
            checked += 1
    assert checked >= 6
    assert '/camera/color/image_raw' in json.dumps(layout['configById']['Image!camera'])
