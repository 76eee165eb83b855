"""`cbf_controller`: barrier state + Odometry + goal (+ plan) -> checked Ackermann commands.

Every ``1/rate_hz`` seconds (``trigger: timer``; or at each new barrier state
with ``trigger: barrier``, the timer then only guards staleness) the node

1. checks that odometry and the barrier state arrived within their timeouts
   and that the barrier state was evaluated for a recent odometry stamp;
   otherwise it commands a stop (speed 0, full braking) and says why;
2. corrects the barrier state for the motion since it was evaluated
   (h + g.dp + 1/2 dp.H.dp, g + H dp: :meth:`convert.BarrierState.corrected`);
3. builds u_ref by pure pursuit along the plan (or straight to the goal, or a
   brake to rest when there is no goal) and filters it with the CBF-QP
   (:class:`semsafe_ros.control.cbf_qp.CbfQpController`, piqp), whose answer
   is checked or replaced by its braking fallback;
4. publishes ``ackermann_msgs/AckermannDriveStamped`` on ``drive`` (or
   ``geometry_msgs/TwistStamped`` on ``cmd_vel`` with ``output: twist``) and
   the QP's numbers on ``cbf_qp/state`` (sensor_msgs/JointState, names below).
"""
from __future__ import annotations

import math
import time

import numpy as np
from rclpy.node import Node

from geometry_msgs.msg import PoseStamped, TwistStamped
from nav_msgs.msg import Odometry, Path
from sensor_msgs.msg import JointState

from ..control.body import body_point
from . import convert as cv
from .common import (LATEST_QOS, MAP_QOS, STATE_QOS, Diagnostics, LatencyStats, RateMeter,
                     Throttle, Watchdog, declare)
from .node_main import run_node

QP_STATE_NAMES = ('u_accel', 'u_tan_steer', 'u_ref_accel', 'u_ref_tan_steer', 'delta',
                  'h_s', 'h_s_corrected', 'h_p', 'safety_margin', 'ok', 'fallback', 'stop',
                  'solve_ms', 'step_ms', 'odom_age_ms', 'barrier_age_ms', 'speed_cmd',
                  'steering_cmd', 'odom_stamp', 'barrier_stamp')


class CbfControllerNode(Node):
    node_name = 'cbf_controller'

    def __init__(self, **node_kwargs):
        # node_kwargs (context, parameter_overrides, ...) let tests run the node in-process.
        super().__init__(self.node_name, **node_kwargs)
        P = self._p = {}
        P['rate_hz'] = declare(self, 'rate_hz', 20.0, 'command rate', 1.0, 500.0)
        P['trigger'] = declare(self, 'trigger', 'timer', "'timer': commands at rate_hz; "
                               "'barrier': a command per new barrier state (the timer guards "
                               "staleness)")
        P['output'] = declare(self, 'output', 'ackermann', "'ackermann' (AckermannDriveStamped "
                              "on drive) or 'twist' (TwistStamped on cmd_vel)")
        P['frame_id'] = declare(self, 'frame_id', 'base_link', 'frame of the commands')
        P['map_frame'] = declare(self, 'map_frame', 'map', 'world frame of the barrier '
                                 'state, goal and plan (messages in another frame are refused)')
        P['odom_timeout'] = declare(self, 'odom_timeout', 0.25, 'stop when odometry is '
                                    'older than this [s]', 0.01, 10.0)
        P['barrier_timeout'] = declare(self, 'barrier_timeout', 0.3, 'stop when the barrier '
                                       'state is older than this [s]', 0.01, 10.0)
        P['max_extrapolation'] = declare(self, 'max_extrapolation', 0.5, 'stop when the robot '
                                         'is farther than this from where the barrier state '
                                         'was evaluated [m]', 0.01, 100.0)
        P['wait_for_plan'] = declare(self, 'wait_for_plan', True, 'with a goal but no plan '
                                     'yet, hold the car at rest (a graph with a planner); '
                                     'false: head straight for the goal (no planner)')
        P['use_perception'] = declare(self, 'use_perception', True, 'add the perception row '
                                      'when the barrier state carries h_p')
        P['wheelbase'] = declare(self, 'wheelbase', 0.33, 'L [m]', 0.01, 10.0)
        P['v_min'] = declare(self, 'v_min', -0.3, 'most negative speed [m/s]', -10.0, 0.0)
        P['v_max'] = declare(self, 'v_max', 1.0, 'top speed [m/s]', 0.0, 50.0)
        P['a_max'] = declare(self, 'a_max', 1.0, 'largest acceleration [m/s^2]', 0.01, 50.0)
        P['a_brake'] = declare(self, 'a_brake', 2.0, 'largest deceleration [m/s^2]', 0.01,
                               50.0)
        P['steer_max'] = declare(self, 'steer_max', 0.45, 'steering limit [rad]', 0.01, 1.5)
        P['k1'] = declare(self, 'k1', 2.0, 'HOCBF gain k1 [1/s]', 1e-3, 1e3)
        P['k2'] = declare(self, 'k2', 2.0, 'HOCBF gain k2 [1/s]', 1e-3, 1e3)
        P['gamma_p'] = declare(self, 'gamma_p', 1.0, 'perception row gain [1/s]', 1e-3, 1e3)
        P['lambda_delta'] = declare(self, 'lambda_delta', 10.0, 'perception slack weight',
                                    1e-6, 1e6)
        P['mean_hessian_retry_h'] = declare(self, 'mean_hessian_retry_h', 0.1, 'a safety row '
                                            'no input meets at h_s >= this is retried with '
                                            "the barrier's mean Hessian (a soft-min ridge; "
                                            'docs/control.md) before the fallback [m] (1e6: '
                                            'never)', -1e6, 1e6)
        P['perception_min_h_s'] = declare(self, 'perception_min_h_s', 0.15, 'the perception '
                                          'row is used only while h_s is at least this [m]',
                                          -1e6, 1e6)
        P['progress_window'] = declare(self, 'progress_window', 5.0, 'leave the perception '
                                       'row out when the robot moved less than '
                                       'progress_min in this long [s] (0: never)', 0.0, 600.0)
        P['progress_min'] = declare(self, 'progress_min', 0.1, 'progress that keeps the '
                                    'perception row [m]', 0.0, 100.0)
        P['progress_hold'] = declare(self, 'progress_hold', 5.0, 'how long the perception '
                                     'row stays out after a stall [s]', 0.0, 600.0)
        P['backup_hold'] = declare(self, 'backup_hold', 2.0, 'back up with the opposite lock '
                                   'once the safety row has held the car at rest against what '
                                   'it faces this long [s] (0: never; docs/control.md)', 0.0,
                                   600.0)
        P['backup_distance'] = declare(self, 'backup_distance', 0.3, 'how far each back-up '
                                       'reverses [m]', 0.01, 10.0)
        P['backup_speed'] = declare(self, 'backup_speed', 0.2, 'reverse speed of a back-up '
                                    '(at most -v_min) [m/s]', 0.01, 10.0)
        P['lookahead'] = declare(self, 'lookahead', 0.3, 'pure-pursuit lookahead [m]', 0.01,
                                 10.0)
        P['v_des'] = declare(self, 'v_des', 0.5, 'cruise speed [m/s]', 0.0, 50.0)
        P['goal_tolerance'] = declare(self, 'goal_tolerance', 0.05, 'stop inside this '
                                      'radius of the goal [m]', 0.001, 10.0)
        if P['trigger'] not in ('timer', 'barrier'):
            raise ValueError(f"trigger must be 'timer' or 'barrier', got {P['trigger']!r}")
        if P['output'] not in ('ackermann', 'twist'):
            raise ValueError(f"output must be 'ackermann' or 'twist', got {P['output']!r}")
        period = 1.0 / P['rate_hz']
        if period >= min(P['odom_timeout'], P['barrier_timeout']):
            raise ValueError(f'1/rate_hz = {period:.3f} s must be shorter than the input '
                             f'timeouts, or a stale input would go unnoticed for too long')

        from ..control.cbf_qp import CbfQpController, QpParams
        from ..control.dynamics import Ackermann
        from ..control.nominal import PurePursuit
        from ..control.progress import ProgressGuard, ProgressParams
        from ..control.recovery import BackUpRecovery, RecoveryParams
        from ..control.rows import RowGains
        self.dyn = Ackermann(wheelbase=P['wheelbase'], v_min=P['v_min'], v_max=P['v_max'],
                             a_max=P['a_max'], a_brake=P['a_brake'], steer_max=P['steer_max'])
        self.qp = CbfQpController(self.dyn, QpParams(
            gains=RowGains(k1=P['k1'], k2=P['k2'], gamma_p=P['gamma_p']),
            lambda_delta=P['lambda_delta'], dt=period,
            mean_hessian_retry_h=P['mean_hessian_retry_h'],
            perception_min_h_s=P['perception_min_h_s']))
        self.pursuit = PurePursuit(lookahead=P['lookahead'], v_des=P['v_des'],
                                   goal_tolerance=P['goal_tolerance'])
        self.progress = ProgressGuard(ProgressParams(P['progress_window'], P['progress_min'],
                                                     P['progress_hold']))
        self.recovery = BackUpRecovery(self.dyn, RecoveryParams(
            hold_time=P['backup_hold'], back_distance=P['backup_distance'],
            back_speed=P['backup_speed']))
        self.period = period

        self.odom = None        # cv.OdomState
        self.barrier = None     # cv.BarrierState
        self.goal = None        # (4,) x, y, z, yaw
        self.plan = None        # (K, 3), kept as one object so pure pursuit tracks progress
        self.watch = Watchdog({'odom': P['odom_timeout'], 'barrier_state': P['barrier_timeout']})
        self.log = Throttle(self.get_logger())
        self.diag = Diagnostics(self)
        self.rate = RateMeter()
        self.lat = LatencyStats()
        self.stopped_reason = 'starting'
        self._said_waiting = False

        if P['output'] == 'ackermann':
            from ackermann_msgs.msg import AckermannDriveStamped
            self.pub_cmd = self.create_publisher(AckermannDriveStamped, 'drive', STATE_QOS)
        else:
            self.pub_cmd = self.create_publisher(TwistStamped, 'cmd_vel', STATE_QOS)
        self.pub_qp = self.create_publisher(JointState, 'cbf_qp/state', STATE_QOS)
        self.create_subscription(Odometry, 'odom', self.on_odom, LATEST_QOS)
        self.create_subscription(JointState, 'barrier_state', self.on_barrier, STATE_QOS)
        self.create_subscription(PoseStamped, 'goal_pose', self.on_goal, MAP_QOS)
        self.create_subscription(Path, 'plan', self.on_plan, MAP_QOS)
        self.create_timer(period, self.on_timer)
        self.diag.status(Diagnostics.WARN, 'waiting for odometry and barrier state')
        self.get_logger().info(f'cbf_controller up: {P["output"]} at {P["rate_hz"]:g} Hz, '
                               f'trigger {P["trigger"]}')

    # ------------------------------------------------------------------ inputs
    def on_odom(self, msg: Odometry):
        try:
            self.odom = cv.odometry_to_state(msg)
        except ValueError as e:
            self.diag.count('odom_rejected')
            self.log('warn', 'odom', f'odometry rejected: {e}')
            return
        self.watch.feed('odom')

    def on_barrier(self, msg: JointState):
        try:
            cv.check_frame('barrier state', msg, self._p['map_frame'])
            self.barrier = cv.msg_to_barrier_state(msg)
        except ValueError as e:
            # A malformed state does not refresh the watchdog: the robot stops on timeout.
            self.diag.count('barrier_rejected')
            self.log('error', 'barrier', f'barrier state rejected: {e}')
            return
        self.watch.feed('barrier_state')
        if self._p['trigger'] == 'barrier':
            self.control()

    def on_goal(self, msg: PoseStamped):
        try:
            cv.check_frame('goal', msg, self._p['map_frame'])
            self.goal = cv.pose_to_xyz_yaw(msg)
        except ValueError as e:
            self.log('warn', 'goal', f'goal rejected: {e}')
            return
        self.get_logger().info(f'goal: {np.round(self.goal[:3], 3).tolist()}')

    def on_plan(self, msg: Path):
        try:
            cv.check_frame('plan', msg, self._p['map_frame'])
            pts = cv.path_to_array(msg)
        except ValueError as e:
            self.log('warn', 'plan', f'plan rejected: {e}')
            return
        if len(pts) >= 2:
            self.plan = pts
            self.pursuit.reset()
        else:
            self.plan = None

    def on_timer(self):
        if self._p['trigger'] == 'timer' or self.watch.stale():
            self.control()

    # ------------------------------------------------------------------ control
    def _why_stop(self):
        stale = self.watch.stale()
        if stale:
            return 'stale or missing input: ' + ', '.join(
                f'{n} ({self.watch.age(n):.2f} s)' if math.isfinite(self.watch.age(n))
                else f'{n} (never received)' for n in stale)
        b, s = self.barrier, self.odom
        lag = s.stamp - b.stamp
        if lag > self._p['barrier_timeout']:
            return f'barrier state is for odometry {lag:.2f} s older than the latest'
        if -lag > self._p['barrier_timeout']:   # a clock mix-up, not a fresh state
            return f'barrier state is stamped {-lag:.2f} s after the latest odometry'
        away = float(np.linalg.norm(s.position[:3] - b.eval_state[:3]))
        if away > self._p['max_extrapolation']:
            return (f'barrier state was evaluated {away:.2f} m from the robot (more than '
                    f'max_extrapolation {self._p["max_extrapolation"]} m)')
        return None

    def control(self):
        t0 = time.perf_counter()
        why = self._why_stop()
        if why is not None:
            self.publish_stop(why)
            return
        s, b = self.odom, self.barrier
        self.dyn.z = s.z
        x = np.array([s.x, s.y, s.yaw, s.v])
        # the barrier state is for the body point body_offset ahead (the car's critical ball)
        h, g, H = b.corrected(body_point(x, b.body_offset, s.z))
        # Before the planner's first path the straight line to the goal may run into what the
        # path goes round (and a car that came to rest facing it cannot turn on the spot).
        waiting = self.goal is not None and self.plan is None and self._p['wait_for_plan']
        if waiting and not self._said_waiting:
            self.get_logger().info('goal but no plan yet: holding at rest until the planner '
                                   'sends one (wait_for_plan)')
        self._said_waiting = waiting
        if self.goal is None or waiting:
            lo, hi = self.dyn.input_bounds(x)
            u_ref = np.array([float(np.clip(-2.0 * s.v, lo[0], hi[0])), 0.0])  # rest
        else:
            path = self.plan if self.plan is not None else np.array(
                [[s.x, s.y, s.z], self.goal[:3]])
            u_ref = self.pursuit(self.dyn, x, path)
        now = self.get_clock().now().nanoseconds * 1e-9
        if self.goal is not None and not waiting:
            n = self.recovery.backups
            u_ref = self.recovery.update(now, x, u_ref, h, g, b.body_offset)
            if self.recovery.backups > n:
                self.diag.count('backups')
                self.get_logger().info(f'held at rest against the barrier (h_s = {h:.3f}) for '
                                       f'{self._p["backup_hold"]:g} s: backing up '
                                       f'{self._p["backup_distance"]:g} m (backup_hold)')
        else:
            self.recovery.reset()
        perception = None
        progressing = self.progress.update(now, (s.x, s.y))
        if self._p['use_perception'] and b.perception_active:
            if progressing:
                perception = (b.h_p, b.grad_p)
            else:   # no progress with the row: the task goes first for a while
                self.diag.count('perception_progress_holds')
        safety = (h, g, H) if b.hessian_mean is None else (h, g, H, b.hessian_mean)
        res = self.qp.step(x, u_ref, safety=safety, perception=perception,
                           safety_offset=b.body_offset)
        if res.stop:
            self.publish_stop(f'controller: {res.status}', res)
            return
        a, tan_d = float(res.u[0]), float(res.u[1])
        v_cmd = _speed_after(s.v, a, self.period, self.dyn)
        steer = math.atan(tan_d)
        self.publish_command(v_cmd, steer, a, res, h)
        if not res.ok:
            self.diag.count('qp_fallbacks')
            self.log('warn', 'qp', f'QP {res.status}: sent the fallback input, the one that best '
                     f'meets the safety row (h_s = {h:.3f})')
        self.lat.add(1e3 * (time.perf_counter() - t0))
        if self.stopped_reason:
            self.get_logger().info(f'commanding again (was stopped: {self.stopped_reason})')
            self.stopped_reason = None

    def publish_command(self, speed, steer, accel, res, h_corr, stop=False):
        stamp = self.get_clock().now().to_msg()
        if self._p['output'] == 'ackermann':
            msg = cv.make_ackermann(steer, speed, abs(accel), stamp=stamp,
                                    frame_id=self._p['frame_id'])
        else:
            msg = cv.make_twist(speed, speed * math.tan(steer) / self.dyn.wheelbase, stamp=stamp,
                                frame_id=self._p['frame_id'])
        self.pub_cmd.publish(msg)
        self.rate.tick()
        s, b = self.odom, self.barrier
        vals = {
            'u_accel': accel, 'u_tan_steer': math.tan(steer),
            'u_ref_accel': res.u_ref[0] if res is not None else 0.0,
            'u_ref_tan_steer': res.u_ref[1] if res is not None else 0.0,
            'delta': res.delta if res is not None else 0.0,
            'h_s': b.h_s if b is not None else 0.0, 'h_s_corrected': h_corr,
            'h_p': b.h_p if b is not None and b.perception_active else 0.0,
            'safety_margin': res.safety_margin if res is not None else 0.0,
            'ok': 1.0 if res is not None and res.ok else 0.0,
            'fallback': 1.0 if res is None or res.fallback_used else 0.0,
            'stop': 1.0 if stop else 0.0,
            'solve_ms': res.solve_ms if res is not None else 0.0,
            'step_ms': res.step_ms if res is not None else 0.0,
            'odom_age_ms': _ms(self.watch.age('odom')),
            'barrier_age_ms': _ms(self.watch.age('barrier_state')),
            'speed_cmd': speed, 'steering_cmd': steer,
            'odom_stamp': s.stamp if s is not None else 0.0,
            'barrier_stamp': b.stamp if b is not None else 0.0,
        }
        st = JointState()
        st.header = cv.make_header(stamp, self._p['frame_id'])
        st.name = list(QP_STATE_NAMES)
        st.position = [float(vals[k]) if math.isfinite(vals[k]) else -1.0
                       for k in QP_STATE_NAMES]
        self.pub_qp.publish(st)
        lat = self.lat.summary()
        self.diag.set('rate_hz', self.rate.rate())
        self.diag.set('control_ms_median', lat['median'])
        self.diag.set('control_ms_p99', lat['p99'])
        self.diag.set('speed_cmd', speed)
        self.diag.set('odom_age_ms', vals['odom_age_ms'])
        self.diag.set('barrier_age_ms', vals['barrier_age_ms'])
        self.diag.set('h_s_corrected', h_corr)
        if stop:
            self.diag.status(Diagnostics.ERROR, f'stopped: {self.stopped_reason}')
        elif res is not None and not res.ok:
            self.diag.status(Diagnostics.WARN, f'QP {res.status}: braking')
        else:
            self.diag.status(Diagnostics.OK, 'ok')

    def publish_stop(self, why: str, res=None):
        kind = why.split('(')[0]  # the reason without the ages, so the log line is not repeated
        if self.stopped_reason is None or kind != self.stopped_reason.split('(')[0]:
            self.get_logger().warning(f'STOP: {why}')
            self.diag.count('stops')
        self.stopped_reason = why
        self.publish_command(0.0, 0.0, self.dyn.a_brake, res, 0.0, stop=True)


def _speed_after(v: float, a: float, dt: float, dyn) -> float:
    """Speed set-point one period ahead; braking ends at rest, never reverses on the brake."""
    vn = v + a * dt
    if v > 0 and a < 0:
        vn = max(vn, 0.0)
    elif v < 0 and a > 0:
        vn = min(vn, 0.0)
    return float(np.clip(vn, dyn.v_min, dyn.v_max))


def _ms(age_s: float) -> float:
    return 1e3 * age_s if math.isfinite(age_s) else -1.0


def main(args=None):
    return run_node(CbfControllerNode, args)
