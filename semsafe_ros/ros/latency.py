"""Node-graph latency benchmark: odometry in -> command out, through real node processes.

    .venv/bin/python -m semsafe_ros.ros.latency [--gaussians 300000] [--trigger barrier|timer]
                                                [--seconds 20] [--rate 30] [--json]

Starts ``barrier_node`` and ``cbf_controller`` as their own processes with
config/semsafe.yaml, publishes a map of ``--gaussians`` real Gaussians (the
plant splat of ../shared/data, tiled side by side when more are asked for than
it has), a goal, and odometry at ``--rate`` Hz stamped with the wall clock,
moving the robot back and forth 0.15-0.55 m from the plant. A sample is the
time from publishing an odometry message to receiving the controller's
``cbf_qp/state`` whose ``barrier_stamp`` is that odometry's stamp, i.e. the
command computed from the barrier evaluated at that pose (the drive command
goes out just before it). With ``--trigger timer`` the controller's 20 Hz tick
adds up to one period of waiting; ``barrier`` computes a command per barrier
state. Prints median, p99 and max with the machine and settings.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

import numpy as np

from ..bench.common import machine as common_machine

REPO = pathlib.Path(__file__).resolve().parents[2]
PLANT = REPO.parent / 'shared' / 'data' / 'splats' / 'plant.ply'


def tiled_plant(n: int, base=None, spacing: float = 1.2):
    """n real Gaussians: ``base`` (default the plant splat), tiled along y (``spacing``
    units apart) as often as needed."""
    if base is None:
        from ..map.ply import read_ply
        base = read_ply(PLANT)
    gmap = base
    for k in range(1, -(-n // len(base))):
        g = base.copy()
        g.means = g.means + np.array([0.0, spacing * k, 0.0])
        g.invalidate()
        gmap = gmap.concatenate(g)
    return gmap.subset(np.arange(n))


def machine() -> str:
    m = common_machine()
    return f"{m['cores']} cores, {m['cpu']}, load average {m['loadavg_1min']:.1f} at start"

def run(gaussians: int, trigger: str, seconds: float, rate: float, warmup: float = 3.0,
        controller_rate: float = None):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import JointState, PointCloud2

    from . import convert as cv
    from .common import MAP_QOS, STATE_QOS
    gmap = tiled_plant(gaussians)
    cloud = cv.map_to_cloud(gmap, 0.0, 'map')
    params = str(REPO / 'config' / 'semsafe.yaml')
    exe = pathlib.Path(sys.executable).parent
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    procs = [subprocess.Popen([str(exe / 'barrier_node'), '--ros-args', '--params-file', params,
                               '-p', 'markers_rate_hz:=0.0'], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL),
             subprocess.Popen([str(exe / 'cbf_controller'), '--ros-args', '--params-file',
                               params, '-p', f'trigger:={trigger}', '-p', 'wait_for_plan:=false']
                              + (['-p', f'rate_hz:={controller_rate}'] if controller_rate else []),
                              env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    rclpy.init()
    node = rclpy.create_node('latency_probe')
    sent = {}           # odometry stamp (ns) -> monotonic publish time
    lat, evals, steps = [], [], []
    lock = threading.Lock()

    def on_qp(msg):
        t = time.monotonic()
        d = dict(zip(msg.name, msg.position))
        if d.get('stop', 1.0) > 0.5:
            return
        key = int(round(d['barrier_stamp'] * 1e6))
        with lock:
            t0 = sent.pop(key, None)
        if t0 is not None:
            lat.append((t0, 1e3 * (t - t0)))
            steps.append(d['step_ms'])

    def on_state(msg):
        evals.append(msg.position[list(msg.name).index('eval_ms')])

    node.create_subscription(JointState, 'cbf_qp/state', on_qp, STATE_QOS)
    node.create_subscription(JointState, 'barrier_state', on_state, STATE_QOS)
    pub_map = node.create_publisher(PointCloud2, 'map/labelled', MAP_QOS)
    pub_goal = node.create_publisher(PoseStamped, 'goal_pose', MAP_QOS)
    pub_odom = node.create_publisher(Odometry, 'odom', 10)
    pub_map.publish(cloud)
    pub_goal.publish(cv.make_pose_stamped(1.0, 0.0))
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    stop = threading.Event()
    xmin = float(gmap.means[:, 0].min())

    def feed():
        k = 0
        period = 1.0 / rate
        nxt = time.monotonic()
        while not stop.is_set():
            ph = (k * period) % 8.0
            x = xmin - 0.15 - 0.4 * (ph / 4.0 if ph < 4.0 else (8.0 - ph) / 4.0)
            now_ns = time.time_ns()
            stamp = cv.ns_to_stamp(now_ns)
            T = np.eye(4)
            T[0, 3], T[1, 3] = x, 0.0
            msg = cv.make_odometry(T, 0.2, 0.0, stamp)
            key = int(round(cv.stamp_to_sec(stamp) * 1e6))
            with lock:
                sent[key] = time.monotonic()
                for old in [s for s in sent if s < key - 5_000_000]:
                    del sent[old]  # never answered (e.g. during start-up)
            pub_odom.publish(msg)
            k += 1
            nxt += period
            time.sleep(max(0.0, nxt - time.monotonic()))

    th = threading.Thread(target=feed, daemon=True)
    t_start = time.monotonic()
    th.start()
    try:
        # wait for the first live command (the map is indexed first), then measure
        while time.monotonic() - t_start < 120 and not lat:
            ex.spin_once(timeout_sec=0.05)
        if not lat:
            raise RuntimeError('no command came back within 120 s')
        t_meas = time.monotonic() + warmup
        while time.monotonic() < t_meas + seconds:
            ex.spin_once(timeout_sec=0.05)
    finally:
        stop.set()
        th.join(2)
        for p in procs:
            p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
        node.destroy_node()
        rclpy.try_shutdown()
    ms = np.array([m for t0, m in lat if t0 >= t_meas])
    ev = np.array(evals[-len(ms):]) if len(ms) else np.array([])
    st = np.array(steps[-len(ms):]) if len(ms) else np.array([])
    return {
        'gaussians': int(len(gmap)), 'trigger': trigger, 'odom_rate_hz': rate,
        'controller_rate_hz': controller_rate or 'config default',
        'samples': int(len(ms)), 'answered_fraction': round(len(ms) / (seconds * rate), 3),
        'latency_ms': {'median': float(np.median(ms)), 'p99': float(np.percentile(ms, 99)),
                       'max': float(ms.max())} if len(ms) else {},
        'barrier_eval_ms_median': float(np.median(ev)) if len(ev) else None,
        'controller_step_ms_median': float(np.median(st)) if len(st) else None,
        'machine': machine(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--gaussians', type=int, default=300_000)
    ap.add_argument('--trigger', choices=['barrier', 'timer'], default='barrier')
    ap.add_argument('--seconds', type=float, default=20.0)
    ap.add_argument('--rate', type=float, default=30.0, help='odometry rate [Hz]')
    ap.add_argument('--controller-rate', type=float, default=None,
                    help="cbf_controller rate_hz (default: config/semsafe.yaml's)")
    ap.add_argument('--json', action='store_true')
    a = ap.parse_args(argv)
    if not PLANT.exists():
        print(f'latency: {PLANT} not found', file=sys.stderr)
        return 1
    r = run(a.gaussians, a.trigger, a.seconds, a.rate, controller_rate=a.controller_rate)
    if a.json:
        print(json.dumps(r))
    else:
        lm = r['latency_ms']
        print(f"odometry -> command, {r['gaussians']} Gaussians, trigger {r['trigger']}, "
              f"odometry {r['odom_rate_hz']:g} Hz: median {lm.get('median', float('nan')):.2f} "
              f"ms, p99 {lm.get('p99', float('nan')):.2f} ms, max {lm.get('max', float('nan')):.2f}"
              f" ms over {r['samples']} samples ({100 * r['answered_fraction']:.0f}% answered); "
              f"barrier eval median {r['barrier_eval_ms_median']:.2f} ms, QP step median "
              f"{r['controller_step_ms_median']:.2f} ms; {r['machine']}")
    return 0


if __name__ == '__main__':
    sys.exit(main())
