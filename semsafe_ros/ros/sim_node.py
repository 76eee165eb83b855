"""`sim_robot` node: the simulator standing in for the car (docs/simulator.md).

A thin adapter over :func:`semsafe_ros.sim.world.build_world`: the same
library steps the same world as the in-process runs, so the same parameters
and the same command sequence give the same trajectory.

Publishes (stamps are simulation time, also published on ``/clock``):
  ``odom`` nav_msgs/Odometry (base pose in ``frame_id``; twist in the base frame),
  ``camera/color/image_raw`` sensor_msgs/Image rgb8,
  ``camera/depth/image_raw`` sensor_msgs/Image 32FC1 (metres, 0 = invalid),
  ``camera/class/image_raw`` sensor_msgs/Image mono8 (class ids, 255 = nothing hit),
  ``camera/camera_info`` sensor_msgs/CameraInfo,
  ``sim/clearance`` std_msgs/Float64 (ground-truth clearance, < 0 = collision),
  ``sim/collision`` std_msgs/Bool, ``/clock`` rosgraph_msgs/Clock.
Subscribes: ``drive`` ackermann_msgs/AckermannDriveStamped (Ackermann and unicycle),
  ``cmd_vel`` geometry_msgs/TwistStamped (unicycle: linear.x, angular.z),
  ``accel`` geometry_msgs/AccelStamped (double integrator: linear).

Modes: ``lockstep: true`` publishes the state of step k and waits for a
command stamped at or after t_k before integrating step k (re-publishing the
state every ``lockstep_republish`` s while it waits): an exact, reproducible
closed loop whatever the machine load. ``lockstep: false`` steps on a wall
timer at ``real_time_factor`` with the newest command; a command older than
``command_timeout`` (wall clock) is replaced by a stop.
"""
from __future__ import annotations

import math
import time

import numpy as np
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image
from nav_msgs.msg import Odometry
from std_msgs.msg import Bool, Float64
from geometry_msgs.msg import AccelStamped, TwistStamped

from .common import SENSOR_QOS, STATE_QOS, declare
from .convert import (CameraModel, array_to_image, make_camera_info, make_odometry,
                      sec_to_stamp, stamp_to_sec)
from .node_main import run_node


class SimRobotNode(Node):
    node_name = 'sim_robot'

    def __init__(self, **node_kwargs):
        # node_kwargs (context, parameter_overrides, ...) as the other nodes: tests, --help.
        super().__init__(self.node_name, **node_kwargs)
        from semsafe_ros.sim.scenes import Scene, make_scene
        from semsafe_ros.sim.sensors import CameraIntrinsics, CameraMount, DepthNoise
        from semsafe_ros.sim.world import ActuatorParams, WorldConfig, build_world
        P = {}
        P['scene_dir'] = declare(self, 'scene_dir', '', 'scene written by "semsafe scene" '
                                 '("" = generate from scene_kind and scene_seed)')
        P['scene_kind'] = declare(self, 'scene_kind', 'room', 'room | corridor | office')
        P['scene_seed'] = declare(self, 'scene_seed', 0, 'procedural scene seed', 0, 2**31 - 1)
        P['dynamics'] = declare(self, 'dynamics', 'ackermann',
                                'ackermann | unicycle | double-integrator')
        P['dt'] = declare(self, 'dt', 0.05, 'integration period [s]', 1e-4, 1.0)
        P['height'] = declare(self, 'height', 0.25, 'robot centre height [m]', 0.0, 5.0)
        P['robot_radius'] = declare(self, 'robot_radius', 0.2, 'ground-truth body radius [m]',
                                    0.0, 5.0)
        P['wheelbase'] = declare(self, 'wheelbase', 0.33, 'Ackermann wheelbase [m]', 0.01, 10.0)
        P['actuator_delay'] = declare(self, 'actuator_delay', 0.0, 'command delay [s]', 0.0, 5.0)
        P['steer_rate_max'] = declare(self, 'steer_rate_max', 3.0, 'steering servo rate [rad/s]',
                                      0.01, 100.0)
        P['camera_every'] = declare(self, 'camera_every', 2, 'render every k-th step', 1, 1000)
        P['width'] = declare(self, 'width', 320, 'image width [px]', 8, 4096)
        P['height_px'] = declare(self, 'height_px', 240, 'image height [px]', 8, 4096)
        P['fx'] = declare(self, 'fx', 262.5, 'focal length [px]', 1.0, 1e5)
        P['camera_xyz'] = declare(self, 'camera_xyz', [0.10, 0.0, 0.30],
                                  'camera position in the base frame [m]')
        P['camera_pitch'] = declare(self, 'camera_pitch', 0.0, 'camera pitch, down positive '
                                    '[rad]', -1.5, 1.5)
        P['depth_sigma_0'] = declare(self, 'depth_sigma_0', 0.0, 'depth noise [m]', 0.0, 1.0)
        P['depth_sigma_2'] = declare(self, 'depth_sigma_2', 0.0, 'depth noise per m^2 [1/m]',
                                     0.0, 1.0)
        P['depth_dropout'] = declare(self, 'depth_dropout', 0.0, 'dropped pixel fraction',
                                     0.0, 1.0)
        P['max_range'] = declare(self, 'max_range', 10.0, 'depth range [m]', 0.1, 100.0)
        P['camera_model'] = declare(self, 'camera_model', 'auto',
                                    'what the camera renders: mesh (raycast, exact depth) | '
                                    'splat (the ground-truth splat, project renderer; about '
                                    '20-40x slower per frame) | auto (mesh when the scene '
                                    'has one)')
        P['seed'] = declare(self, 'seed', 0, 'sensor noise seed', 0, 2**31 - 1)
        P['lockstep'] = declare(self, 'lockstep', False, 'wait for a command per step')
        P['lockstep_republish'] = declare(self, 'lockstep_republish', 0.2, 're-publish the '
                                          'state while waiting [s]', 0.01, 10.0)
        P['real_time_factor'] = declare(self, 'real_time_factor', 1.0, 'free-run speed-up',
                                        0.01, 100.0)
        P['command_timeout'] = declare(self, 'command_timeout', 0.5, 'stop on older commands '
                                       '(free run, wall clock) [s]', 0.01, 60.0)
        P['max_steps'] = declare(self, 'max_steps', 0, 'stop stepping after this many (0 = '
                                 'never)', 0, 2**31 - 1)
        P['frame_id'] = declare(self, 'frame_id', 'map', 'world frame of the odometry')
        P['base_frame_id'] = declare(self, 'base_frame_id', 'base_link', 'robot frame')
        P['camera_frame_id'] = declare(self, 'camera_frame_id', 'camera_optical_frame',
                                       'optical frame of the images')
        self.P = P
        scene = (Scene.load(P['scene_dir']) if P['scene_dir']
                 else make_scene(P['scene_kind'], P['scene_seed']))
        intr = CameraIntrinsics(P['width'], P['height_px'], P['fx'], P['fx'],
                                (P['width'] - 1) / 2.0, (P['height_px'] - 1) / 2.0)
        cfg = WorldConfig(dt=P['dt'], actuator=ActuatorParams(P['actuator_delay'],
                                                              P['steer_rate_max']),
                          camera=intr, mount=CameraMount(tuple(P['camera_xyz']), P['camera_pitch']),
                          noise=DepthNoise(P['depth_sigma_0'], P['depth_sigma_2'],
                                           P['depth_dropout'], max_range=P['max_range']),
                          camera_model=P['camera_model'], seed=P['seed'])
        kw = {'wheelbase': P['wheelbase']} if P['dynamics'] == 'ackermann' else {}
        self.world = build_world(scene, P['dynamics'], height=P['height'],
                                 robot_radius=P['robot_radius'], config=cfg, **kw)
        self.cam_model = CameraModel(intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy)
        self._cmd = np.zeros(self.world.dyn.m)
        self._cmd_stamp = -math.inf          # sim-time stamp of the newest command
        self._cmd_wall = -math.inf           # wall time it arrived
        self._published_k = -1
        self._last_pub_wall = 0.0

        self.pub_odom = self.create_publisher(Odometry, 'odom', SENSOR_QOS)
        self.pub_rgb = self.create_publisher(Image, 'camera/color/image_raw', SENSOR_QOS)
        self.pub_depth = self.create_publisher(Image, 'camera/depth/image_raw', SENSOR_QOS)
        self.pub_class = self.create_publisher(Image, 'camera/class/image_raw', SENSOR_QOS)
        self.pub_info = self.create_publisher(CameraInfo, 'camera/camera_info', SENSOR_QOS)
        self.pub_clear = self.create_publisher(Float64, 'sim/clearance', STATE_QOS)
        self.pub_coll = self.create_publisher(Bool, 'sim/collision', STATE_QOS)
        self.pub_clock = self.create_publisher(Clock, '/clock', 10)
        from ackermann_msgs.msg import AckermannDriveStamped
        self.create_subscription(AckermannDriveStamped, 'drive', self.on_drive, STATE_QOS)
        self.create_subscription(TwistStamped, 'cmd_vel', self.on_twist, STATE_QOS)
        self.create_subscription(AccelStamped, 'accel', self.on_accel, STATE_QOS)
        if P['lockstep']:
            self.create_timer(0.002, self.tick_lockstep)
        else:
            self.create_timer(P['dt'] / P['real_time_factor'], self.tick_free)
        self.publish_state()
        self.get_logger().info(
            f'sim_robot up: {scene.kind} scene (seed {scene.seed}), {P["dynamics"]}, dt {P["dt"]} s, '
            f'{"lockstep" if P["lockstep"] else "free run"}; camera extrinsic for the mapper '
            f'[tx,ty,tz,qw,qx,qy,qz] = {self._extrinsic()}')

    def _extrinsic(self):
        from .convert import matrix_to_quat
        T = self.world.cfg.mount.T_base_camera()
        return [round(float(v), 6) for v in list(T[:3, 3]) + list(matrix_to_quat(T[:3, :3]))]

    # ---------------------------------------------------------------- commands
    def _accept(self, u, stamp_msg):
        u = np.asarray(u, dtype=np.float64)
        if not np.isfinite(u).all():
            self.get_logger().warn('non-finite command ignored', throttle_duration_sec=2.0)
            return
        self._cmd = u
        self._cmd_stamp = stamp_to_sec(stamp_msg)
        self._cmd_wall = time.monotonic()

    def on_drive(self, msg):
        from semsafe_ros.sim.world import DriveCommand
        d = msg.drive
        cmd = DriveCommand(speed=d.speed, acceleration=d.acceleration,
                           steering_angle=d.steering_angle,
                           steering_angle_velocity=d.steering_angle_velocity)
        if not cmd.finite:
            self.get_logger().warn('drive command with non-finite numbers: taken as a stop',
                                   throttle_duration_sec=2.0)
            if not self.P['lockstep']:   # free run: brake at every step, as on a stale command
                self._cmd_wall = -math.inf
                return
        try:
            self._accept(self.world.drive_to_input(cmd), msg.header.stamp)
        except ValueError as e:
            self.get_logger().warn(f'drive command ignored: {e}', throttle_duration_sec=2.0)

    def on_twist(self, msg):
        if self.world.dyn.name != 'unicycle':
            self.get_logger().warn('cmd_vel is for the unicycle model', throttle_duration_sec=5.0)
            return
        self._accept([msg.twist.linear.x, msg.twist.angular.z], msg.header.stamp)

    def on_accel(self, msg):
        if self.world.dyn.name != 'double-integrator':
            self.get_logger().warn('accel is for the double integrator', throttle_duration_sec=5.0)
            return
        a = msg.accel.linear
        self._accept([a.x, a.y, a.z], msg.header.stamp)

    # ---------------------------------------------------------------- stepping
    def _done(self) -> bool:
        return 0 < self.P['max_steps'] <= self.world.k

    def tick_lockstep(self):
        if self._done():
            return
        if self._cmd_stamp >= self.world.t - 1e-6:
            u, self._cmd_stamp = self._cmd, -math.inf
            self.world.step(u)
            self.publish_state()
        elif time.monotonic() - self._last_pub_wall > self.P['lockstep_republish']:
            self.publish_state(images=False)   # the commander may have joined late

    def tick_free(self):
        if self._done():
            return
        fresh = time.monotonic() - self._cmd_wall <= self.P['command_timeout']
        if fresh:
            u = self._cmd
        else:  # stale: stop (brake as hard as the model allows)
            u = self.world.dyn.brake_input(self.world.x, dt=self.world.cfg.dt)
        self.world.step(u)
        self.publish_state()

    # ---------------------------------------------------------------- output
    def publish_state(self, images: bool = True):
        w = self.world
        stamp = sec_to_stamp(w.t)
        self.pub_clock.publish(Clock(clock=stamp))
        x = w.x
        if w.dyn.name == 'ackermann':
            v, omega = float(x[3]), float(x[3]) * math.tan(w.steer) / w.dyn.wheelbase
        elif w.dyn.name == 'unicycle':
            u = w.history[-1].u_applied if w.history else np.zeros(2)
            v, omega = float(u[0]), float(u[1])
        else:
            v, omega = float(np.linalg.norm(x[3:6])), 0.0
        odom = make_odometry(w.T_world_base(), v, omega, stamp, self.P['frame_id'],
                             self.P['base_frame_id'])
        if w.dyn.name == 'double-integrator':
            t = odom.twist.twist.linear
            t.x, t.y, t.z = (float(c) for c in x[3:6])
        self.pub_odom.publish(odom)
        contact = w.history[-1].contact if w.history else w.initial_contact
        self.pub_clear.publish(Float64(data=float(contact.clearance)))
        self.pub_coll.publish(Bool(data=bool(contact.collided)))
        if images and w.camera is not None and w.k != self._published_k \
                and w.k % self.P['camera_every'] == 0:
            f = w.observe()
            cf = self.P['camera_frame_id']
            self.pub_rgb.publish(array_to_image(f.rgb, 'rgb8', stamp, cf))
            self.pub_depth.publish(array_to_image(f.depth, '32FC1', stamp, cf))
            self.pub_class.publish(array_to_image(f.class_id, 'mono8', stamp, cf))
            self.pub_info.publish(make_camera_info(self.cam_model, stamp, cf))
            self._published_k = w.k
        self._last_pub_wall = time.monotonic()


def main(args=None):
    return run_node(SimRobotNode, args)

