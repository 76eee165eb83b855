"""The simulated world: a robot of the control core's dynamics in a ground-truth scene.

:class:`World` steps at a fixed period ``dt``:

1. the command enters the actuator: a FIFO of ``delay_steps`` (the actuator
   delay), then clipped to the model's input box at the current state
   (``Dynamics.input_bounds``); for the Ackermann model a steering servo with
   a rate limit sits between the commanded and the applied steering angle;
2. the state is integrated with the model's own ``Dynamics.step`` (the same
   integrator the controller's tests use);
3. the ground truth is checked (:mod:`semsafe_ros.sim.collision`), independent
   of anything the controller knows, and one :class:`StepRecord` is logged.

``observe`` renders RGB, depth and class-id images from the camera pose with
frame-indexed noise, so the same seed gives the same images whether the world
is driven in-process (:func:`run_episode`) or by the ``sim_robot`` node.

Commands: the dynamics input ``u`` (:meth:`World.step`), or an Ackermann drive
command (:class:`semsafe_ros.control.actuation.DriveCommand`: speed,
acceleration, steering angle, steering-angle velocity, as
``ackermann_msgs/AckermannDrive`` carries them; :meth:`World.step_drive`).
"""
from __future__ import annotations

import csv
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, List, Optional

import numpy as np

from semsafe_ros.control.actuation import DriveCommand  # noqa: F401 (the drive command type)
from semsafe_ros.control.dynamics import Ackermann, DoubleIntegrator, Dynamics, Unicycle

from .collision import Contact, MeshCollision, RobotBody, SplatCollision
from .scenes import Scene
from .sensors import (CameraIntrinsics, CameraMount, DepthNoise, Frame, RaycastCamera,
                      SplatCamera, pose_matrix)


@dataclass
class ActuatorParams:
    delay: float = 0.0              # command-to-actuation delay [s], rounded to whole steps
    steer_rate_max: float = 3.0     # steering servo rate limit [rad/s] (Ackermann)
    speed_tau: float = 0.25         # speed servo time constant when a command sets no acceleration [s]


@dataclass
class StepRecord:
    t: float
    x: np.ndarray                   # state after the step
    u_cmd: np.ndarray               # command given this step
    u_applied: np.ndarray           # what the dynamics received (delayed, clipped)
    contact: Contact


@dataclass
class WorldConfig:
    dt: float = 0.05
    actuator: ActuatorParams = field(default_factory=ActuatorParams)
    camera: CameraIntrinsics = field(default_factory=CameraIntrinsics)
    mount: CameraMount = field(default_factory=CameraMount)
    noise: DepthNoise = field(default_factory=DepthNoise)
    collision: str = 'auto'          # 'mesh' | 'splat' | 'auto' (mesh when the scene has one)
    # What the camera renders: 'mesh' (RaycastCamera: exact depth, per-triangle class ids),
    # 'splat' (SplatCamera: the ground-truth splat through the project's renderer, median
    # depth, the class of the heaviest Gaussian per pixel) or 'auto' (mesh when the scene
    # has one, else its splat)
    camera_model: str = 'auto'
    splat_opacity_min: float = 0.1
    splat_k_sigma: float = 1.0
    collision_horizon: float = 2.0
    seed: int = 0

    def __post_init__(self):
        if not self.dt > 0:
            raise ValueError(f'dt must be > 0, got {self.dt}')
        if self.actuator.delay < 0 or self.actuator.steer_rate_max <= 0:
            raise ValueError(f'invalid actuator parameters {self.actuator}')
        if self.collision not in ('auto', 'mesh', 'splat'):
            raise ValueError(f'collision must be auto, mesh or splat, got {self.collision!r}')
        if self.camera_model not in ('auto', 'mesh', 'splat'):
            raise ValueError(f'camera_model must be auto, mesh or splat, '
                             f'got {self.camera_model!r}')


def default_body(dyn: Dynamics, radius: float) -> RobotBody:
    """One ball for the point models; the Ackermann footprint as a row of balls whose
    rear edge sits behind the rear axle (the model's reference point)."""
    from semsafe_ros.control.body import footprint_of
    fp = footprint_of(dyn, radius)   # the balls the controller's body rows see too
    if fp is not None:
        return RobotBody.footprint(fp.length, fp.width, 0.0, rear_overhang=fp.rear_overhang,
                                   n=fp.count)
    return RobotBody.ball(radius)


def _make_camera(scene: Scene, cfg: WorldConfig):
    """(kind, camera) for ``cfg.camera_model``; (None, None) for 'auto' in a scene with
    neither a mesh nor a splat."""
    kind = cfg.camera_model
    if kind == 'auto':
        kind = 'mesh' if scene.mesh is not None else 'splat'
    if kind == 'mesh':
        if scene.mesh is None:
            raise ValueError('camera_model mesh: this scene has no mesh (use splat)')
        return kind, RaycastCamera(scene.mesh, cfg.camera, cfg.noise, cfg.seed)
    # a scene without a mesh has only the splat it was loaded with (none to sample)
    splat = scene.splat if scene.mesh is not None else getattr(scene, '_splat', None)
    if splat is None or len(splat) == 0:
        if cfg.camera_model == 'auto':
            return None, None
        raise ValueError('camera_model splat: this scene has no Gaussians to render')
    return kind, SplatCamera(splat, cfg.camera, cfg.noise, cfg.seed)


class World:
    """One robot in one scene; deterministic in (scene, dynamics, x0, config)."""

    def __init__(self, scene: Scene, dynamics: Dynamics, x0, config: WorldConfig = None,
                 body: Optional[RobotBody] = None, robot_radius: float = 0.2,
                 with_camera: bool = True):
        self.scene = scene
        self.dyn = dynamics
        self.cfg = config or WorldConfig()
        self.body = body or default_body(dynamics, robot_radius)
        kind = self.cfg.collision
        if kind == 'auto':
            kind = 'mesh' if scene.mesh is not None else 'splat'
        self.collision_kind = kind
        self.collision = (MeshCollision(scene) if kind == 'mesh'
                          else SplatCollision(scene.splat, self.cfg.splat_opacity_min,
                                              self.cfg.splat_k_sigma))
        self.camera_kind, self.camera = None, None
        if with_camera:
            self.camera_kind, self.camera = _make_camera(scene, self.cfg)
        self.delay_steps = int(round(self.cfg.actuator.delay / self.cfg.dt))
        self.reset(x0)

    # ---- state ---------------------------------------------------------
    def reset(self, x0) -> None:
        x0 = np.asarray(x0, dtype=np.float64).reshape(-1)
        if x0.shape != (self.dyn.n,) or not np.isfinite(x0).all():
            raise ValueError(f'initial state must be {self.dyn.n} finite numbers for '
                             f'{self.dyn.name}, got {x0.tolist()}')
        self.x0 = x0.copy()
        self.x = x0.copy()
        self.t = 0.0
        self.k = 0
        self.steer = 0.0
        self._queue = deque([np.zeros(self.dyn.m)] * self.delay_steps)
        self.history: List[StepRecord] = []
        self.initial_contact = self.check()

    def pose(self) -> np.ndarray:
        """(x, y, z, yaw) of the base."""
        return self.dyn.pose(self.x)

    def T_world_base(self) -> np.ndarray:
        return pose_matrix(*self.pose())

    def check(self) -> Contact:
        if self.collision_kind == 'splat':
            return self.collision.check(self.body, self.T_world_base(), self.cfg.collision_horizon)
        return self.collision.check(self.body, self.T_world_base())

    @property
    def collided(self) -> bool:
        return any(r.contact.collided for r in self.history)

    # ---- stepping ------------------------------------------------------
    def step(self, u) -> StepRecord:
        """Apply the dynamics input ``u`` (through delay and limits) for one period."""
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        if u.shape != (self.dyn.m,):
            raise ValueError(f'{self.dyn.name} takes {self.dyn.m} inputs, got {u.shape}')
        if not np.isfinite(u).all():
            u = np.zeros(self.dyn.m)  # a broken command actuates nothing rather than NaN
        self._queue.append(u.copy())
        u_act = self._queue.popleft()
        lo, hi = self.dyn.input_bounds(self.x)
        u_act = np.clip(u_act, lo, hi)
        if isinstance(self.dyn, Ackermann):
            # The steering servo follows tan(steer) commands at a bounded rate.
            target = math.atan(float(u_act[1]))
            rate = self.cfg.actuator.steer_rate_max * self.cfg.dt
            self.steer += float(np.clip(target - self.steer, -rate, rate))
            self.steer = float(np.clip(self.steer, -self.dyn.steer_max, self.dyn.steer_max))
            u_act = np.array([u_act[0], math.tan(self.steer)])
        self.x = self.dyn.step(self.x, u_act, self.cfg.dt)
        self.t = round((self.k + 1) * self.cfg.dt, 9)
        self.k += 1
        rec = StepRecord(self.t, self.x.copy(), u, u_act, self.check())
        self.history.append(rec)
        return rec

    def drive_to_input(self, cmd: DriveCommand) -> np.ndarray:
        """The dynamics input that realises an Ackermann drive command at the current state.

        Speed: with ``acceleration`` set, that acceleration toward ``speed``
        (less when ``speed`` is reached within the period); without it, a
        first-order speed servo ``(speed - v) / speed_tau``. Either is then
        clipped to the model's box.
        Steering: ``tan(steering_angle)``, rate-limited by the command's
        steering-angle velocity when set. Unicycle: (speed, speed * tan(delta) / L)
        with L = 1; double integrator: not a drive model. A command with non-finite
        numbers is the model's brake for this step (ending at rest, not reversing).
        """
        if not cmd.finite:   # a broken command is a brake (to rest, not past it), not a coast
            return self.dyn.brake_input(self.x, dt=self.cfg.dt)
        if isinstance(self.dyn, Ackermann):
            v = float(self.x[3])
            if cmd.acceleration > 0:
                a = float(np.clip((cmd.speed - v) / self.cfg.dt, -abs(cmd.acceleration),
                                  abs(cmd.acceleration)))
            else:
                a = (cmd.speed - v) / self.cfg.actuator.speed_tau
            delta = cmd.steering_angle
            if cmd.steering_angle_velocity > 0:
                r = cmd.steering_angle_velocity * self.cfg.dt
                delta = self.steer + float(np.clip(delta - self.steer, -r, r))
            return np.array([a, math.tan(float(np.clip(delta, -1.5, 1.5)))])
        if isinstance(self.dyn, Unicycle):
            return np.array([cmd.speed, cmd.speed * math.tan(cmd.steering_angle)])
        raise ValueError(f'{self.dyn.name} does not take Ackermann drive commands')

    def step_drive(self, cmd: DriveCommand) -> StepRecord:
        return self.step(self.drive_to_input(cmd))

    # ---- sensing -------------------------------------------------------
    def observe(self) -> Frame:
        """RGB, depth and class-id images from the current camera pose."""
        if self.camera is None:
            raise ValueError('this world has no camera (scene without mesh, or with_camera=False)')
        return self.camera.render_from_base(self.T_world_base(), self.cfg.mount, frame_index=self.k)

    # ---- results -------------------------------------------------------
    def trajectory(self) -> np.ndarray:
        """(K+1, 4) poses x, y, z, yaw from the initial state on."""
        return np.array([self.dyn.pose(self.x0)] + [self.dyn.pose(r.x) for r in self.history])

    def write_csv(self, path) -> None:
        """t, pose, state, applied input and ground-truth clearance per step."""
        n, m = self.dyn.n, self.dyn.m
        with open(path, 'w', newline='') as f:
            w = csv.writer(f)
            w.writerow(['t', 'x', 'y', 'z', 'yaw'] + [f'state_{i}' for i in range(n)]
                       + [f'u_{j}' for j in range(m)] + ['clearance', 'collided'])
            for r in self.history:
                p = self.dyn.pose(r.x)
                w.writerow([f'{r.t:.6f}'] + [f'{v:.9g}' for v in p] + [f'{v:.9g}' for v in r.x]
                           + [f'{v:.9g}' for v in r.u_applied]
                           + [f'{r.contact.clearance:.6g}', int(r.contact.collided)])


Policy = Callable[[World], np.ndarray]


@dataclass
class EpisodeResult:
    steps: int
    collided: bool
    first_collision_t: Optional[float]
    min_clearance: float
    reached_goal: bool
    goal_time: Optional[float]
    path_length: float


def run_episode(world: World, policy: Policy, steps: int, goal=None,
                goal_tolerance: float = 0.2, stop_on_collision: bool = False,
                drive: bool = False) -> EpisodeResult:
    """Drive ``world`` in-process for up to ``steps`` periods.

    ``policy(world)`` returns the dynamics input (or a :class:`DriveCommand`
    when ``drive``). The episode ends early at the goal (within
    ``goal_tolerance``, xy for ground models) or, if asked, at a collision.
    """
    goal = None if goal is None else np.asarray(goal, dtype=np.float64)
    planar = not isinstance(world.dyn, DoubleIntegrator)
    first_hit, goal_t = None, None
    start = world.dyn.position(world.x)
    length, prev = 0.0, start
    for _ in range(int(steps)):
        cmd = policy(world)
        rec = world.step_drive(cmd) if drive else world.step(cmd)
        p = world.dyn.position(rec.x)
        length += float(np.linalg.norm(p - prev))
        prev = p
        if rec.contact.collided and first_hit is None:
            first_hit = rec.t
            if stop_on_collision:
                break
        if goal is not None:
            d = np.linalg.norm((p - goal[:3])[:2] if planar else p - goal[:3])
            if d <= goal_tolerance:
                goal_t = rec.t
                break
    clear = [r.contact.clearance for r in world.history] or [world.initial_contact.clearance]
    return EpisodeResult(len(world.history), first_hit is not None, first_hit,
                         float(min(clear)), goal_t is not None, goal_t, length)


def initial_state(dyn: Dynamics, start) -> np.ndarray:
    """The model's state at rest at ``start`` = (x, y, z, yaw) (ground models take z from
    the model, the double integrator from ``start``)."""
    s = np.asarray(start, dtype=np.float64).reshape(-1)
    if s.shape[0] == 3:
        s = np.r_[s, 0.0]
    x, y, z, yaw = s[:4]
    if isinstance(dyn, Ackermann):
        return np.array([x, y, yaw, 0.0])
    if isinstance(dyn, Unicycle):
        return np.array([x, y, yaw])
    if isinstance(dyn, DoubleIntegrator):
        return np.array([x, y, z, 0.0, 0.0, 0.0])
    raise TypeError(f'no initial state rule for {type(dyn).__name__}')


def build_world(scene: Scene, dynamics: str = 'ackermann', height: float = 0.25,
                robot_radius: float = 0.2, config: WorldConfig = None, start=None,
                with_camera: bool = True, **dyn_kwargs) -> World:
    """The one way the CLI, the experiments and the ``sim_robot`` node make a world,
    so that the same arguments give the same trajectories everywhere.

    Ground models move in the plane z = ``height`` (the robot's centre, where the
    barrier is evaluated); the robot starts at rest at ``start`` (default: the
    scene's start pose).
    """
    from semsafe_ros.control.dynamics import make_dynamics
    if dynamics in ('unicycle', 'ackermann'):
        dyn_kwargs.setdefault('z', height)
    dyn = make_dynamics(dynamics, **dyn_kwargs)
    st = np.asarray(scene.start if start is None else start, dtype=np.float64).copy()
    if dynamics == 'double-integrator' and st.shape[0] >= 3 and scene.mesh is not None:
        st[2] = height
    return World(scene, dyn, initial_state(dyn, st), config, robot_radius=robot_radius,
                 with_camera=with_camera)
