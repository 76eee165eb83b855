"""The closed-loop demo: `sim_robot` (the simulator as the car) + the whole node graph over
ROS topics, recorded to MCAP, stopped at the goal or a timeout, summarised and plotted.

    scripts/demo.sh [--out runs/demo] [--scene room] [--seed 0] [--perception on|off|auto]
                    [--sim-seconds 40] [--timeout 150]

Order of events (so that a loaded machine cannot race the car into the unknown):
the recorder and the graph (mapper, labeller, barrier, planner, controller, all
with ``use_sim_time``) start first; the supervisor waits until every node is in
the ROS graph, publishes the latched goal, and only then starts ``sim_robot`` in
lockstep mode (the simulated clock advances one step per command, whatever the
load). The controller runs with ``trigger: barrier``: before the first barrier
state it only sends stops (its stale-input rule), so the car holds still until
the first map is indexed. The run ends when the car is within ``--goal-radius``
of the goal, at ``--sim-seconds`` of simulated time, at ``--timeout`` wall seconds
or when a node dies; the recorder is stopped first (it flushes), then the graph.

Writes OUT/run.mcap, OUT/summary.json, OUT/summary.txt, OUT/trajectory.png and
OUT/logs/<node>.log.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
GRAPH = ('gaussian_mapper', 'semantic_labeler', 'barrier_node', 'astar_planner',
         'cbf_controller')
TOPICS = ['/odom', '/drive', '/barrier_state', '/cbf_qp/state', '/plan', '/goal_pose',
          '/sim/clearance', '/sim/collision', '/diagnostics', '/map/labelled',
          '/barrier_markers', '/clock']
ROBOT_RADIUS = 0.1   # sim_robot's body half-width (the footprint is a row of balls)
WHEELBASE = 0.15   # a small car: its footprint fits a 0.34 m ball about the rear axle
CAMERA_PITCH = 0.35  # down: the near field is in view
PERCEPTION_MAX_MS = 1000.0  # slower per h_p evaluation: stale before barrier_node's max_age (2 s) half the time


def _extrinsic(pitch: float) -> str:
    from semsafe_ros.ros.convert import matrix_to_quat
    from semsafe_ros.sim.sensors import CameraMount
    q = matrix_to_quat(CameraMount((0.1, 0.0, 0.3), pitch).T_base_camera()[:3, :3])
    return '[0.1,0.0,0.3,' + ','.join(f'{v:.9f}' for v in q) + ']'


def bounding_radius(radius: float = ROBOT_RADIUS, wheelbase: float = WHEELBASE) -> float:
    """Radius of the ball about the odometry point (the rear axle) that contains the
    simulated car's footprint: the barrier's robot_radius, so h_s >= 0 means no contact."""
    from semsafe_ros.control.dynamics import Ackermann
    from semsafe_ros.sim.world import default_body
    body = default_body(Ackermann(wheelbase=wheelbase), radius)
    return float(np.max(np.linalg.norm(body.balls[:, :2], axis=1) + body.balls[:, 3]))


def body_balls(radius: float = ROBOT_RADIUS, wheelbase: float = WHEELBASE):
    """(offsets ahead of the rear axle, radius) of the balls that cover the simulated car's
    footprint (control.body.CarFootprint, the simulator's ground-truth body): the barrier
    node's body_offsets and robot_radius, so h_s >= 0 at every ball means no contact."""
    from semsafe_ros.control.body import CarFootprint
    fp = CarFootprint.of(wheelbase, radius)
    return [float(d) for d in fp.offsets], float(fp.ball_radius)


def graph_overrides(kind: str, seed: int, perception: bool, sim_seconds: float,
                    annotations: str, dt: float = 0.05) -> dict:
    """Per-node parameter overrides of the demo (on top of config/semsafe.yaml)."""
    ext = _extrinsic(CAMERA_PITCH)
    r_safe = round(bounding_radius(), 4)   # the planner's: one disk the whole car fits in
    offsets, r_ball = body_balls()
    body = '[' + ','.join(f'{d:.5f}' for d in offsets) + ']'
    sim_t = ['use_sim_time:=true']
    return {
        'gaussian_mapper': sim_t + [f'camera_extrinsic:={ext}', 'publish_rate_hz:=1.0',
                                    'pixel_stride:=1'],
        # the scene's box annotations (InteriorGS-style) label every map at once; the
        # class-image path relabels by rendering and lagged far behind on 2 busy cores
        'semantic_labeler': sim_t + [f'annotation_file:={annotations}'],
        # the floor the car drives on is mapped too: not an obstacle
        # the barrier sees the car's body balls (the controller builds its row at the lowest)
        'barrier_node': sim_t + [f'robot_radius:={r_ball:.5f}', f'body_offsets:={body}',
                                 'ground_z:=0.05', 'markers_rate_hz:=1.0',
                                 f'camera_extrinsic:={ext}',
                                 f'perception.enabled:={str(perception).lower()}'],
        'astar_planner': sim_t + [f'robot_radius:={r_safe}', 'inflation_margin:=0.1', 'z_min:=-0.15',
                                  'z_max:=1.0'],
        # room scale: a longer lookahead; no reversing (the camera looks forward, the space
        # behind is unmapped); a command per barrier state; timeouts on the wall clock
        # generous enough for a loaded machine (lockstep: the sim waits, nothing moves).
        # The controller runs on the wall clock: its stale-input stops (before the first
        # barrier state) are stamped later than any sim time, so they step the lockstep sim
        # (the car held at rest, the camera frames flowing to the mapper) instead of
        # waiting for a sim clock that only a command can advance.
        'cbf_controller': ['trigger:=barrier', 'lookahead:=0.8', 'v_des:=0.4',
                                   'odom_timeout:=1.0', 'barrier_timeout:=1.0',
                                   'v_min:=0.0', 'goal_tolerance:=0.2',
                                   f'wheelbase:={WHEELBASE}'],
        'sim_robot': [f'scene_kind:={kind}', f'scene_seed:={seed}', 'lockstep:=true',
                      f'dt:={dt}', f'max_steps:={int(math.ceil(sim_seconds / dt)) + 1}',
                      f'camera_pitch:={CAMERA_PITCH}', 'width:=160', 'height_px:=120',
                      'fx:=131.25', f'robot_radius:={ROBOT_RADIUS}', 'camera_every:=3',
                      f'wheelbase:={WHEELBASE}'],
    }


def perception_check(scene) -> tuple[bool, str]:
    """Time one h_p evaluation on the scene's ground-truth splat (a stand-in for the map
    the car builds) at the demo's camera: on when it fits the barrier node's rate."""
    try:
        from semsafe_ros.perception.pose import CameraMount
        from semsafe_ros.perception.utility import PerceptionParams, PerceptionUtility
        from semsafe_ros.ros.common import extrinsic_matrix
        sx, sy = float(scene.start[0]), float(scene.start[1])
        near = np.linalg.norm(scene.splat.means[:, :2] - [sx, sy], axis=1) < 3.0
        ids = np.nonzero(near)[0]
        ext = [float(v) for v in _extrinsic(CAMERA_PITCH).strip('[]').split(',')]
        pose = [sx, sy, 0.25, float(scene.start[3])]
        # the first evaluation pays one-off costs (allocation, torch warm-up): a small map
        # warms up, the second evaluation on the map near the start is the one timed
        gmap = scene.splat.subset(ids)
        pu = PerceptionUtility(scene.splat.subset(ids[:1000]),
                               mount=CameraMount(matrix=extrinsic_matrix(ext)),
                               params=PerceptionParams())
        pu.evaluate(pose)
        pu = PerceptionUtility(gmap, mount=CameraMount(matrix=extrinsic_matrix(ext)),
                               params=PerceptionParams())
        ms = pu.evaluate(pose).time_ms
    except Exception as e:  # a perception failure must not stop the demo
        return False, f'perception off: the check failed ({e!r})'
    if ms > PERCEPTION_MAX_MS:
        return False, (f'perception off: one h_p evaluation takes {ms:.0f} ms on this machine '
                       f'(> {PERCEPTION_MAX_MS:.0f} ms) on {len(gmap)} Gaussians')
    return True, f'perception on: one h_p evaluation takes {ms:.0f} ms on {len(gmap)} Gaussians'


class Supervisor:
    """A small rclpy node: waits for the graph, publishes the goal, watches the car."""

    def __init__(self, goal_xy):
        import rclpy
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Odometry
        from std_msgs.msg import Float64
        from .common import MAP_QOS, SENSOR_QOS, STATE_QOS
        from .convert import make_pose_stamped, odometry_to_state
        self.rclpy = rclpy
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node('demo_supervisor', context=self.ctx)
        from rclpy.executors import SingleThreadedExecutor
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.goal_xy = np.asarray(goal_xy, float)
        self.pos, self.t_sim, self.min_clear = None, 0.0, math.inf
        self.min_goal_distance = math.inf
        self._to_state = odometry_to_state
        self.node.create_subscription(Odometry, 'odom', self._on_odom, SENSOR_QOS)
        self.node.create_subscription(Float64, 'sim/clearance', self._on_clear, STATE_QOS)
        self.pub_goal = self.node.create_publisher(PoseStamped, 'goal_pose', MAP_QOS)
        self._goal_msg = make_pose_stamped(float(goal_xy[0]), float(goal_xy[1]))

    def _on_odom(self, msg):
        try:
            s = self._to_state(msg)
        except ValueError:
            return
        self.pos, self.t_sim = np.array([s.x, s.y]), s.stamp
        self.min_goal_distance = min(self.min_goal_distance, self.distance_to_goal())

    def _on_clear(self, msg):
        self.min_clear = min(self.min_clear, float(msg.data))

    def spin(self, seconds: float):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=min(0.05, max(end - time.monotonic(), 0.0)))

    def nodes_up(self, names) -> set:
        have = {n for n, _ in self.node.get_node_names_and_namespaces()}
        return set(names) - have

    def publish_goal(self):
        self.pub_goal.publish(self._goal_msg)

    def distance_to_goal(self) -> float:
        return math.inf if self.pos is None else float(np.linalg.norm(self.pos - self.goal_xy))

    def close(self):
        self.ex.shutdown()
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.ctx)


def _start(name, cmd, logdir, env):
    f = open(logdir / f'{name}.log', 'w')
    return subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT,
                            start_new_session=True)


def _stop(procs, timeout=8.0):
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    end = time.monotonic() + timeout
    for p in procs.values():
        try:
            p.wait(max(end - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def run_demo(out, kind='room', seed=0, perception='on', sim_seconds=40.0, timeout=150.0,
             goal_radius=0.3, params=None, log=print) -> dict:
    from semsafe_ros.sim.scenes import make_scene
    t_start = time.monotonic()
    out = pathlib.Path(out)
    logdir = out / 'logs'
    logdir.mkdir(parents=True, exist_ok=True)
    bag = out / 'run.mcap'
    if bag.exists():
        bag.unlink()
    scene = make_scene(kind, seed)
    if perception == 'auto':
        p_on, why = perception_check(scene)
    else:
        p_on, why = perception == 'on', f'perception {perception} (--perception)'
    log(f'demo: {kind} scene seed {seed}, goal {np.round(scene.goal[:2], 2).tolist()}; {why}')
    exe = pathlib.Path(sys.executable).parent
    params = str(params or REPO / 'config' / 'semsafe.yaml')
    # the supervisor (in this process) and the children discover each other the same way
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    ann = out / 'annotations.json'
    ann.write_text(json.dumps(scene.annotations()))
    ov = graph_overrides(kind, seed, p_on, sim_seconds, str(ann))

    def node_cmd(name):
        cmd = [str(exe / name), '--ros-args', '--params-file', params]
        for o in ov[name]:
            cmd += ['-p', o]
        return cmd

    procs = {}
    sup = None
    reason = 'timeout'
    t_clock = None
    try:
        procs['recorder'] = _start('recorder', [str(exe / 'semsafe'), 'bag', 'record', '--out',
                                                str(bag), '--topics', *TOPICS], logdir, env)
        for name in GRAPH:
            procs[name] = _start(name, node_cmd(name), logdir, env)
        sup = Supervisor(scene.goal[:2])
        # the graph must be up before the clock starts
        while sup.nodes_up(GRAPH) and time.monotonic() - t_start < timeout:
            dead = [n for n, p in procs.items() if p.poll() is not None]
            if dead:
                raise RuntimeError(f'{dead[0]} exited during start-up (see {logdir}/{dead[0]}.log)')
            sup.spin(0.25)
        missing = sup.nodes_up(GRAPH)
        if missing:
            raise RuntimeError(f'graph not up within {timeout:.0f} s: {sorted(missing)}')
        sup.publish_goal()
        sup.spin(1.0)  # the recorder discovers the topics; the latched goal reaches everyone
        log(f'demo: graph up after {time.monotonic() - t_start:.1f} s; starting sim_robot')
        t_clock = time.monotonic()
        procs['sim_robot'] = _start('sim_robot', node_cmd('sim_robot'), logdir, env)
        while True:
            sup.spin(0.2)
            if sup.distance_to_goal() <= goal_radius:
                reason = 'goal'
                break
            if sup.t_sim >= sim_seconds - 1e-6:
                reason = 'sim time limit'
                break
            if time.monotonic() - t_start > timeout:
                reason = 'wall timeout'
                break
            dead = [n for n, p in procs.items() if p.poll() is not None]
            if dead:
                reason = f'{dead[0]} exited'
                break
        log(f'demo: stopping ({reason}) at sim t = {sup.t_sim:.1f} s')
        sup.spin(1.5)  # the recorder's best-effort subscriptions catch up before it stops
    finally:
        t_end = time.monotonic()
        rec = procs.pop('recorder', None)
        if rec is not None and rec.poll() is None:
            rec.send_signal(signal.SIGINT)
            try:
                rec.wait(30)
            except subprocess.TimeoutExpired:
                rec.kill()
        _stop(procs)
        if sup is not None:
            sup.close()
    wall = t_end - (t_clock or t_end)
    series = _series(bag)   # read the bag once: the summary and the plot share it
    summary = summarize_demo(bag, scene, goal_radius, series=series)
    live_goal = sup.min_goal_distance if sup is not None else math.inf
    # the supervisor sees every odometry; the recording (best effort) may miss the last ones
    summary['reached_goal'] = summary['reached_goal'] or live_goal <= goal_radius
    summary['min_distance_to_goal_live_m'] = round(live_goal, 3) if math.isfinite(live_goal) \
        else None
    summary.update({
        'stop_reason': reason, 'scene': {'kind': kind, 'seed': seed},
        'perception': {'enabled': p_on, 'why': why},
        'wall_s_total': round(time.monotonic() - t_start, 1),
        'wall_s_closed_loop': round(wall, 1),
        'real_time_factor': round(summary['sim_time_s'] / wall, 3) if wall > 0 else None,
        'command_rate_wall_hz': round(summary['commands'] / wall, 2) if wall > 0 else None,
        'logs': str(logdir)})
    if p_on and summary['h_p_active_fraction'] < 0.2:
        summary['perception']['why'] += (f"; h_p was fresh for only "
                                         f"{100 * summary['h_p_active_fraction']:.0f}% of the "
                                         f"barrier states (too slow on this machine)")
    (out / 'summary.json').write_text(json.dumps(summary, indent=2, default=float) + '\n')
    (out / 'summary.txt').write_text(format_demo(summary) + '\n')
    plot_demo(bag, scene, out / 'trajectory.png', summary, series=series)
    return summary


def _series(bag):
    """Odometry, barrier states, QP states, clearance and commands from the recorded run."""
    from rclpy.serialization import deserialize_message
    from . import convert as cv
    from .bag import bag_info, iter_bag
    info = bag_info(bag)
    cls = {t: cv.message_class(i.msgtype) for t, i in info.topics.items()}
    S = {k: [] for k in ('odom', 'barrier', 'qp', 'clear', 'coll', 'cmd')}
    for m in iter_bag(bag, [t for t in ('/odom', '/barrier_state', '/cbf_qp/state',
                                        '/sim/clearance', '/sim/collision', '/drive')
                            if t in cls]):
        msg = deserialize_message(m.data, cls[m.topic])
        t = m.log_time_ns * 1e-9
        if m.topic == '/odom':
            s = cv.odometry_to_state(msg)
            S['odom'].append((t, s.stamp, s.x, s.y, s.v))
        elif m.topic == '/barrier_state':
            try:
                b = cv.msg_to_barrier_state(msg)
            except ValueError:
                continue
            S['barrier'].append((t, b.stamp, b.h_s, b.h_p if b.perception_active else math.nan))
        elif m.topic == '/cbf_qp/state':
            d = dict(zip(msg.name, msg.position))
            S['qp'].append((t, d['ok'], d['fallback'], d['stop'], d['speed_cmd']))
        elif m.topic == '/sim/clearance':
            S['clear'].append((t, float(msg.data)))
        elif m.topic == '/sim/collision':
            S['coll'].append((t, bool(msg.data)))
        elif m.topic == '/drive':
            S['cmd'].append((t, cv.stamp_to_sec(msg.header.stamp), float(msg.drive.speed)))
    width = {'odom': 5, 'barrier': 4, 'qp': 5, 'clear': 2, 'coll': 2, 'cmd': 3}
    return {k: np.array(v, float).reshape(len(v), width[k]) for k, v in S.items()}


RECORD_SKEW_S = 0.1  # [s] tolerance for cross-topic log order in the recorded bag


def summarize_demo(bag, scene, goal_radius, series=None) -> dict:
    S = _series(bag) if series is None else series
    od, br, qp, cl, co, cmd = (S[k] for k in ('odom', 'barrier', 'qp', 'clear', 'coll', 'cmd'))
    goal = np.asarray(scene.goal[:2], float)
    d_goal = np.linalg.norm(od[:, 2:4] - goal, axis=1) if len(od) else np.array([math.inf])
    t_sim = float(od[:, 1].max()) if len(od) else 0.0
    reached = bool(d_goal.min() <= goal_radius)
    t_goal = float(od[np.argmax(d_goal <= goal_radius), 1]) if reached else None
    # before the first barrier state the car must hold still
    t_first_b = float(br[0, 0]) if len(br) else math.inf
    before = od[od[:, 0] < t_first_b] if len(od) else od
    moved_before = (float(np.linalg.norm(before[:, 2:4] - before[0, 2:4], axis=1).max())
                    if len(before) else 0.0)
    # The recorder's log order across topics is not causal: the first live command can be
    # logged a few ms before the barrier state it answers. Count commands logged clearly
    # (RECORD_SKEW_S) before the first barrier state.
    cmd_before = cmd[cmd[:, 0] < t_first_b - RECORD_SKEW_S] if len(cmd) else cmd
    live = qp[:, 3] < 0.5 if len(qp) else np.zeros(0, bool)
    return {
        'bag': str(bag), 'reached_goal': reached, 'goal_time_sim_s': t_goal,
        'sim_time_s': round(t_sim, 2),
        'final_distance_to_goal_m': round(float(d_goal[-1]), 3),
        'path_length_m': round(float(np.linalg.norm(np.diff(od[:, 2:4], axis=0), axis=1).sum()), 3)
        if len(od) > 1 else 0.0,
        'barrier_states': int(len(br)),
        'min_h_s': float(br[:, 2].min()) if len(br) else None,
        'h_p_active_fraction': float(np.isfinite(br[:, 3]).mean()) if len(br) else 0.0,
        'commands': int(len(cmd)),
        'command_rate_sim_hz': round(len(cmd) / t_sim, 2) if t_sim > 0 else None,
        'max_speed_cmd_before_first_barrier': float(np.abs(cmd_before[:, 2]).max())
        if len(cmd_before) else 0.0,
        'moved_before_first_barrier_m': round(moved_before, 4),
        'qp_solved': int((qp[:, 1] > 0.5).sum()) if len(qp) else 0,
        'qp_failures': int(((qp[:, 1] < 0.5) & live).sum()) if len(qp) else 0,
        'stops': int((qp[:, 3] > 0.5).sum()) if len(qp) else 0,
        'collision_steps': int(co[:, 1].sum()) if len(co) else 0,
        'min_clearance_m': float(cl[:, 1].min()) if len(cl) else None,
    }


def format_demo(s: dict) -> str:
    f = lambda v, d=3: 'n/a' if v is None else (f'{v:.{d}f}' if isinstance(v, float) else str(v))  # noqa: E731,E501
    return '\n'.join([
        f"closed-loop demo: {s['scene']['kind']} seed {s['scene']['seed']}, {s['perception']['why']}",
        f"goal reached: {s['reached_goal']} (at sim t = {f(s['goal_time_sim_s'], 1)} s; "
        f"stopped: {s['stop_reason']}, final distance {f(s['final_distance_to_goal_m'])} m)",
        f"sim time {s['sim_time_s']} s in {s['wall_s_closed_loop']} s wall "
        f"(real-time factor {f(s['real_time_factor'])}; {s['wall_s_total']} s with start-up)",
        f"collisions (ground truth): {s['collision_steps']} steps; min clearance "
        f"{f(s['min_clearance_m'])} m",
        f"barrier states: {s['barrier_states']}; min h_s {f(s['min_h_s'], 4)} m; "
        f"h_p active {100 * s['h_p_active_fraction']:.0f}%",
        f"commands: {s['commands']} ({f(s['command_rate_sim_hz'], 1)} Hz sim, "
        f"{f(s['command_rate_wall_hz'], 1)} Hz wall); QP solved {s['qp_solved']}, "
        f"failures {s['qp_failures']}, stops {s['stops']}",
        f"before the first barrier state: moved {s['moved_before_first_barrier_m']} m, "
        f"max speed command {f(s['max_speed_cmd_before_first_barrier'])} m/s",
        f"path length {s['path_length_m']} m; bag {s['bag']}"])


def plot_demo(bag, scene, png, summary, series=None):
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    S = _series(bag) if series is None else series
    od, br = S['odom'], S['barrier']
    fig = plt.figure(figsize=(13, 5.5))
    gs = fig.add_gridspec(2, 2, width_ratios=[1.2, 1])
    ax, ah, ap = fig.add_subplot(gs[:, 0]), fig.add_subplot(gs[0, 1]), fig.add_subplot(gs[1, 1])
    g = scene.splat
    band = (g.means[:, 2] > 0.05) & (g.means[:, 2] < 0.8)
    pts = g.means[band]
    if len(pts) > 20000:
        pts = pts[np.random.default_rng(0).choice(len(pts), 20000, replace=False)]
    ax.scatter(pts[:, 0], pts[:, 1], s=0.3, c='0.6', label='scene (ground-truth splat)')
    if len(od):
        ax.plot(od[:, 2], od[:, 3], 'b-', lw=2, label='car')
    ax.plot(*scene.start[:2], 'go', ms=9, label='start')
    ax.plot(*scene.goal[:2], 'r*', ms=14, label='goal')
    ax.set_aspect('equal')
    ax.set_xlabel('x [m]')
    ax.set_ylabel('y [m]')
    ax.legend(loc='lower left', fontsize=8, framealpha=0.9)
    ax.set_title(f"{summary['scene']['kind']} seed {summary['scene']['seed']}: "
                 f"goal {'reached' if summary['reached_goal'] else 'not reached'}, "
                 f"{summary['collision_steps']} collision steps")
    if len(br):
        ah.plot(br[:, 1], br[:, 2], 'b-', label='h_s (certified lower bound)')
        ah.set_ylim(min(-0.05, float(br[:, 2].min()) - 0.05), min(2.0, float(br[:, 2].max()) + 0.1))
        if np.isfinite(br[:, 3]).any():
            ap.plot(br[:, 1], br[:, 3], 'g.', ms=2, label='h_p (when fresh)')
            hp = br[np.isfinite(br[:, 3]), 3]
            lo, hi = np.percentile(hp, [2, 98])
            ap.set_ylim(min(lo, -0.1) - 0.1, max(hi, 0.1) + 0.1)
    if not (len(br) and np.isfinite(br[:, 3]).any()):
        ap.text(0.02, 0.9, f"h_p: not evaluated ({summary['perception']['why']})",
                transform=ap.transAxes, va='top', fontsize=7, wrap=True)
    for axis, name in ((ah, 'h_s [m]'), (ap, 'h_p')):
        axis.axhline(0.0, color='k', lw=0.8)
        axis.set_ylabel(name)
        axis.legend(loc='upper right', fontsize=8)
    ap.set_xlabel('sim time [s]')
    ap.sharex(ah)
    mh = summary['min_h_s']
    ah.set_title(f"min h_s = {'n/a' if mh is None else round(mh, 3)} m; "
                 f"h_p fresh in {100 * summary['h_p_active_fraction']:.0f}% of the states",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='scripts/demo.sh', description=__doc__.split('\n\n')[0])
    ap.add_argument('--out', default=str(REPO / 'runs' / 'demo'), help='run folder')
    ap.add_argument('--scene', default='room', choices=['room', 'corridor', 'office', 'hall'])
    ap.add_argument('--seed', type=int, default=0, help='scene seed')
    ap.add_argument('--perception', default='on', choices=['auto', 'on', 'off'],
                    help='on (default): the perception row in the graph; auto: on only when '
                         'a standalone h_p evaluation near the start takes < 1 s (pessimistic: '
                         'it times a cold evaluation); off')
    ap.add_argument('--sim-seconds', type=float, default=90.0, help='simulated time limit '
                    '(the run ends at the goal before it)')
    ap.add_argument('--timeout', type=float, default=150.0, help='wall-clock limit [s]')
    ap.add_argument('--goal-radius', type=float, default=0.3, help='goal reached within [m]')
    ap.add_argument('--params', default=None, help='params file (default config/semsafe.yaml)')
    a = ap.parse_args(argv)
    # a domain of its own: other graphs on this machine (tests, other runs) must not feed
    # their maps or odometry into this one
    os.environ.setdefault('ROS_DOMAIN_ID', str(101 + os.getpid() % 100))
    try:
        s = run_demo(a.out, a.scene, a.seed, a.perception, a.sim_seconds, a.timeout,
                     a.goal_radius, a.params)
    except (RuntimeError, ValueError, FileNotFoundError) as e:
        print(f'demo: {e}', file=sys.stderr)
        return 1
    print(format_demo(s))
    print(f'wrote {a.out}/summary.json, summary.txt, trajectory.png, run.mcap')
    if s['collision_steps']:
        return 3
    return 0 if s['reached_goal'] else 4


if __name__ == '__main__':
    sys.exit(main())
