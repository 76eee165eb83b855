"""World stepping: control-core dynamics, actuator delay and limits, ground-truth collisions."""
import csv
import math

import numpy as np
import pytest

from semsafe_ros.control.dynamics import Ackermann, DoubleIntegrator, Unicycle
from semsafe_ros.sim.scenes import Scene, SceneObject, class_table, make_scene
from semsafe_ros.sim.world import (ActuatorParams, DriveCommand, World, WorldConfig,
                                   run_episode)


def _box_scene():
    objs = [SceneObject('floor', np.array([0.0, 0.0, -0.025]), np.array([20.0, 20.0, 0.05])),
            SceneObject('wall', np.array([4.05, 0.0, 1.25]), np.array([0.1, 20.0, 2.5]))]
    return Scene('test', 0, objs, class_table(), np.zeros(4), np.array([8.0, 0, 0]),
                 np.array([[-10, -10, 0], [10, 10, 2.5]]))


def test_actuator_delay_shifts_the_response_by_whole_steps():
    s = _box_scene()
    cfg0 = WorldConfig(dt=0.05)
    cfg2 = WorldConfig(dt=0.05, actuator=ActuatorParams(delay=0.1))
    a = World(s, Unicycle(z=0.3), np.zeros(3), cfg0, with_camera=False)
    b = World(s, Unicycle(z=0.3), np.zeros(3), cfg2, with_camera=False)
    cmds = [np.array([0.3, 0.5 * math.sin(0.2 * k)]) for k in range(40)]
    for u in cmds:
        a.step(u)
        b.step(u)
    assert b.delay_steps == 2
    np.testing.assert_allclose(b.history[1].x, np.zeros(3))     # nothing happens for 2 steps
    np.testing.assert_allclose([r.x for r in b.history[2:]], [r.x for r in a.history[:-2]],
                               atol=1e-12)


def test_input_limits_and_steering_rate():
    s = _box_scene()
    dyn = Ackermann(wheelbase=0.33, a_max=1.0, v_max=1.0, steer_max=0.45, z=0.2)
    w = World(s, dyn, np.array([0.0, 0.0, 0.0, 0.0]),
              WorldConfig(dt=0.05, actuator=ActuatorParams(steer_rate_max=1.0)), with_camera=False)
    w.step(np.array([50.0, 10.0]))
    assert w.x[3] == pytest.approx(0.05)                        # a clipped to a_max
    assert math.atan(w.history[-1].u_applied[1]) == pytest.approx(0.05)   # 1 rad/s * dt
    for _ in range(40):
        w.step(np.array([50.0, 10.0]))
    assert w.x[3] <= dyn.v_max + 1e-9
    assert math.atan(w.history[-1].u_applied[1]) == pytest.approx(0.45)   # steer_max


def test_drive_command_with_acceleration_recovers_the_qp_input():
    s = _box_scene()
    w = World(s, Ackermann(z=0.2), np.array([0.0, 0.0, 0.0, 0.4]), with_camera=False)
    a, delta = -0.8, 0.2
    u = w.drive_to_input(DriveCommand(speed=0.4 + a * w.cfg.dt, steering_angle=delta,
                                      acceleration=abs(a), steering_angle_velocity=0.0))
    np.testing.assert_allclose(u, [a, math.tan(delta)])
    v0 = w.x[3]
    for _ in range(3):   # a broken command is a brake, not a coast at the current speed
        w.step_drive(DriveCommand(float('nan'), 0.0, 0.0, 0.0))
    assert np.isfinite(w.x).all() and w.x[3] < v0 - 0.05
    for _ in range(20):  # ... that ends at rest, not in reverse
        w.step_drive(DriveCommand(float('nan'), 0.0, 0.0, 0.0))
    assert 0.0 <= w.x[3] < 1e-6
    with pytest.raises(ValueError):
        World(s, DoubleIntegrator(), np.zeros(6), with_camera=False).drive_to_input(
            DriveCommand(0.0, 0.0, 0.0, 0.0))


def test_driving_into_the_wall_is_recorded_as_collision():
    s = _box_scene()
    w = World(s, Unicycle(v_max=1.0, z=0.3), np.zeros(3), robot_radius=0.25, with_camera=False)
    res = run_episode(w, lambda world: np.array([1.0, 0.0]), steps=120)
    assert res.collided and res.min_clearance < 0
    assert res.first_collision_t == pytest.approx((4.0 - 0.25) / 1.0, abs=0.06)
    # Stops at the first collision when asked.
    w.reset(np.zeros(3))
    res2 = run_episode(w, lambda world: np.array([1.0, 0.0]), steps=120, stop_on_collision=True)
    assert res2.steps == int(round(res2.first_collision_t / w.cfg.dt))


def test_same_seed_same_run_and_csv(tmp_path):
    s = make_scene('room', 2)
    runs = []
    for _ in range(2):
        w = World(s, Unicycle(z=0.3), np.r_[s.start[:2], s.start[3]],
                  WorldConfig(seed=3), robot_radius=0.2)
        frames = []
        for k in range(10):
            w.step(np.array([0.3, 0.2]))
            if k % 5 == 0:
                frames.append(w.observe())
        runs.append((np.array([r.x for r in w.history]), frames))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    for fa, fb in zip(runs[0][1], runs[1][1]):
        np.testing.assert_array_equal(fa.depth, fb.depth)
        np.testing.assert_array_equal(fa.class_id, fb.class_id)
    w.write_csv(tmp_path / 't.csv')
    rows = list(csv.reader(open(tmp_path / 't.csv')))
    assert rows[0][:5] == ['t', 'x', 'y', 'z', 'yaw'] and len(rows) == 11
    assert w.trajectory().shape == (11, 4)


def test_double_integrator_against_the_real_splat(plant_map):
    scene = Scene('plant', 0, [], class_table(), np.zeros(4), np.zeros(3),
                  np.array([[-1, -1, -1], [1, 1, 1]]))
    scene._splat = plant_map
    w = World(scene, DoubleIntegrator(a_max=2.0), np.array([-1.0, 0, 0, 0, 0, 0]),
              robot_radius=0.05)
    assert w.collision_kind == 'splat' and w.camera_kind == 'splat'   # the splat is all there is
    res = run_episode(w, lambda world: np.array([1.0, 0.0, 0.0]), steps=40)
    assert res.collided        # straight through the plant


def test_bad_initial_state_is_a_clear_error():
    with pytest.raises(ValueError, match='initial state'):
        World(_box_scene(), Unicycle(), np.zeros(4), with_camera=False)
    with pytest.raises(ValueError, match='initial state'):
        World(_box_scene(), Unicycle(), np.array([0.0, np.nan, 0.0]), with_camera=False)


def test_drive_commands_from_the_control_core_are_realised():
    """The controller's ackermann_drive() encoding, through the sim's actuator, gives back u."""
    from semsafe_ros.control.actuation import ackermann_drive
    s = _box_scene()
    dyn = Ackermann(z=0.2)
    w = World(s, dyn, np.array([0.0, 0.0, 0.0, 0.5]), with_camera=False)
    for u in ([0.5, 0.1], [-1.5, -0.3], [0.0, 0.2]):
        cmd = ackermann_drive(dyn, w.x, np.array(u), w.cfg.dt)
        np.testing.assert_allclose(w.drive_to_input(cmd), u, atol=1e-9)


def test_camera_model_selects_what_the_camera_renders():
    """'mesh' raycasts the meshes, 'splat' renders the ground-truth splat, 'auto' takes the
    mesh where there is one and the splat otherwise; both see the wall 4 m ahead."""
    from semsafe_ros.sim.scenes import Scene, sample_splat
    from semsafe_ros.sim.sensors import CameraIntrinsics, RaycastCamera, SplatCamera
    s = _box_scene()
    s._splat = sample_splat(s.mesh, s.classes, density=300.0, seed=0)
    intr = CameraIntrinsics(32, 24, 26.0, 26.0, 15.5, 11.5)
    depth = {}
    for model, cls in (('auto', RaycastCamera), ('mesh', RaycastCamera), ('splat', SplatCamera)):
        w = World(s, Unicycle(z=0.3), np.zeros(3), WorldConfig(camera=intr, camera_model=model))
        assert isinstance(w.camera, cls) and w.camera_kind == ('mesh' if model == 'auto' else model)
        fr = w.observe()
        depth[model] = float(np.median(fr.depth_exact[fr.class_id == s.class_index('wall')]))
    # the camera sits 0.1 m ahead of the base: the wall's face is 3.9 m from it
    assert depth['mesh'] == pytest.approx(3.9, abs=0.01)
    assert depth['splat'] == pytest.approx(3.9, abs=0.05)
    splat_only = Scene('splat-only', 0, [], s.classes, np.zeros(4), np.array([8.0, 0, 0]),
                       s.bounds)
    splat_only._splat = s.splat
    w = World(splat_only, Unicycle(z=0.3), np.zeros(3), WorldConfig(camera=intr))
    assert w.camera_kind == 'splat'
    with pytest.raises(ValueError, match='no mesh'):
        World(splat_only, Unicycle(z=0.3), np.zeros(3), WorldConfig(camera_model='mesh'))
    with pytest.raises(ValueError, match='camera_model'):
        WorldConfig(camera_model='lidar')
