"""In-process closed loop of a ground robot in a simulated scene, on a known map.

One period: pure pursuit along the A* path gives u_ref, the composite barrier
(certified ``bound_low``) and the CBF-QP filter it, and the world integrates
the filtered command through its actuator (for the Ackermann model through
the same ``AckermannDrive`` encoding the controller node sends). The ground
truth (collisions, distance to each class) comes from the scene's meshes,
independent of the map the controller uses.

The controller's map is the scene's ground-truth splat without the floor
(a ground robot rolls on it; the barrier and the planner would otherwise read
the floor as an obstacle under the robot). ``semantic=False`` gives every
Gaussian kappa = 1 (geometry only).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Dict, Optional

import numpy as np


@dataclass
class LoopParams:
    dynamics: str = 'unicycle'
    dt: float = 0.05
    steps: int = 1200
    height: float = 0.25             # robot centre height (barrier evaluated there)
    robot_radius: float = 0.2
    epsilon: float = 0.1             # c = 0.90
    margin: float = 0.1              # soft-min conservatism log(M)/beta
    opacity_min: float = 0.1
    semantic: bool = True
    v_des: float = 0.5
    lookahead: float = 0.6
    grid_resolution: float = 0.1
    inflation_margin: float = 0.1
    goal_tolerance: float = 0.3
    actuator_delay: float = 0.0
    # the car backs up after this long held against what it faces (control.recovery; 0: never)
    backup_hold: float = 2.0
    seed: int = 0


@dataclass
class LoopResult:
    t: np.ndarray                    # (K,)
    pose: np.ndarray                 # (K, 4) x, y, z, yaw after each step (row 0: start)
    h_s: np.ndarray                  # (K,) bound_low at each step's state
    u: np.ndarray
    u_ref: np.ndarray
    clearance: np.ndarray            # ground-truth clearance after each step
    class_distance: Dict[str, np.ndarray]
    plan: np.ndarray
    reached: bool
    goal_time: Optional[float]
    collided: bool
    qp_failures: int
    step_ms: np.ndarray
    summary: dict = field(default_factory=dict)


def controller_map(scene, semantic: bool = True):
    """The scene's splat without the floor surface; kappa = 1 everywhere when not semantic.

    The floor is found geometrically (Gaussians on z = 0 facing up), which also
    holds for a splat loaded from disk and whatever class the table files it under.
    """
    g = scene.splat
    on_floor = np.abs(g.means[:, 2]) < 1e-3
    if g.normals is not None:
        on_floor &= np.abs(g.normals[:, 2]) > 0.9
    g = g.subset(~on_floor)
    if not semantic:
        g.kappa = np.ones(len(g))
    return g


def run_loop(scene, p: LoopParams, start=None, goal=None) -> LoopResult:
    from semsafe_ros.control.actuation import ackermann_drive
    from semsafe_ros.control.body import critical_point, footprint_of
    from semsafe_ros.control.cbf_qp import CbfQpController, QpParams
    from semsafe_ros.control.nominal import PurePursuit
    from semsafe_ros.control.planner import AStarPlanner, GridParams, OccupancyGrid, path_length
    from semsafe_ros.control.recovery import BackUpRecovery, RecoveryParams
    from semsafe_ros.safety.barrier import BarrierParams, SafetyBarrier
    from semsafe_ros.sim.collision import MeshCollision
    from semsafe_ros.sim.world import ActuatorParams, WorldConfig, build_world

    goal = np.asarray(scene.goal if goal is None else goal, dtype=np.float64)
    gmap = controller_map(scene, p.semantic)
    cfg = WorldConfig(dt=p.dt, actuator=ActuatorParams(delay=p.actuator_delay), seed=p.seed)
    world = build_world(scene, p.dynamics, height=p.height, robot_radius=p.robot_radius,
                        config=cfg, start=start, with_camera=False)
    dyn = world.dyn
    # the car's barrier is that of its body balls (control.body), the others' of one ball
    body = footprint_of(dyn, p.robot_radius)
    offsets = (0.0,) if body is None else body.offsets
    barrier = SafetyBarrier(gmap, BarrierParams(
        epsilon=p.epsilon, robot_radius=p.robot_radius if body is None else body.ball_radius,
        opacity_min=p.opacity_min, margin=p.margin))
    grid = OccupancyGrid.from_map(gmap, GridParams(
        resolution=p.grid_resolution, z_min=0.02, z_max=2.0, opacity_min=p.opacity_min,
        robot_radius=p.robot_radius, inflation_margin=p.inflation_margin),
        bounds=(scene.bounds[0, 0], scene.bounds[0, 1], scene.bounds[1, 0], scene.bounds[1, 1]))
    plan = AStarPlanner(grid).plan(world.pose()[:2], goal[:2])
    if not plan.ok:
        raise ValueError(f'A* found no path from the start to the goal: {plan.reason}')
    path = plan.poses
    pp = PurePursuit(lookahead=p.lookahead, v_des=p.v_des, goal_tolerance=0.5 * p.goal_tolerance)
    ctrl = CbfQpController(dyn, QpParams(dt=p.dt))
    gt = world.collision if isinstance(world.collision, MeshCollision) else None
    T, poses, hs, us, urefs, clear, ms = [0.0], [world.pose()], [], [], [], [], []
    cls = {k: [v[0]] for k, v in gt.distance_by_class(world.pose()[None, :3]).items()} if gt else {}
    failures, goal_t = 0, None
    recovery = (BackUpRecovery(dyn, RecoveryParams(hold_time=p.backup_hold))
                if body is not None else None)
    for k in range(p.steps):
        x = world.x
        u_ref = pp(dyn, x, path)
        t0 = time.perf_counter()
        bv, offset = critical_point(barrier.evaluate, x, offsets, dyn.z)
        if recovery is not None:
            u_ref = recovery.update(k * p.dt, x, u_ref, bv.bound_low, bv.grad, offset)
        r = ctrl.step(x, u_ref, bv, safety_offset=offset)
        ms.append((time.perf_counter() - t0) * 1e3)
        failures += int(not r.ok)
        if p.dynamics == 'ackermann':
            rec = world.step_drive(ackermann_drive(dyn, x, r.u, p.dt, stop=r.stop))
        else:
            rec = world.step(r.u)
        hs.append(bv.bound_low)
        us.append(r.u)
        urefs.append(u_ref)
        T.append(rec.t)
        poses.append(world.pose())
        clear.append(rec.contact.clearance)
        if gt:
            for k, v in gt.distance_by_class(world.pose()[None, :3]).items():
                cls[k].append(v[0])
        if np.linalg.norm(world.pose()[:2] - goal[:2]) <= p.goal_tolerance:
            goal_t = rec.t
            break
    poses = np.array(poses)
    res = LoopResult(np.array(T), poses, np.array(hs), np.array(us), np.array(urefs),
                     np.array(clear), {k: np.array(v) for k, v in cls.items()}, path,
                     goal_t is not None, goal_t, world.collided, failures, np.array(ms))
    length = path_length(poses)
    res.summary = {
        'reached': res.reached, 'goal_time': goal_t if goal_t is not None else math.nan,
        'path_length': length,
        'mean_speed': length / max(res.t[-1], 1e-9),
        'mean_h_s': float(np.mean(res.h_s)), 'min_h_s': float(np.min(res.h_s)),
        'min_clearance': float(np.min(res.clearance)), 'collided': res.collided,
        'qp_failures': failures, 'step_ms_median': float(np.median(res.step_ms)),
        'min_distance_by_class': {k: float(v.min()) for k, v in res.class_distance.items()},
        'steps': len(res.h_s),
        'backups': recovery.backups if recovery is not None else 0,
    }
    return res


def draw_scene(ax, scene, alpha=0.8):
    """Top view of the scene's objects (footprints coloured by class), floor omitted."""
    from matplotlib.patches import Polygon
    from semsafe_ros.sim.scenes import _CLASS_COLOURS, _rot_z
    seen = set()
    for o in scene.objects:
        if o.label == 'floor':
            continue
        corners = (np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * 0.5 * o.size[:2]) \
            @ _rot_z(o.yaw)[:2, :2].T + o.center[:2]
        ax.add_patch(Polygon(corners, closed=True, color=_CLASS_COLOURS.get(o.label, (0.5,) * 3),
                             alpha=alpha, label=None if o.label in seen else o.label, lw=0))
        seen.add(o.label)
    lo, hi = scene.bounds
    ax.set_xlim(lo[0] - 0.3, hi[0] + 0.3)
    ax.set_ylim(lo[1] - 0.3, hi[1] + 0.3)
    ax.set_aspect('equal')
