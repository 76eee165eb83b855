"""End to end, with node processes: the real ICL bag replayed through the whole graph by
scripts/replay.sh, and a node killed and restarted while the rest keeps running."""
import json
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]

REPO = pathlib.Path(__file__).resolve().parents[1]
BIN = pathlib.Path(sys.executable).parent


def _qp(msg):
    return dict(zip(msg.name, msg.position))


def test_replay_real_bag_through_the_graph(tmp_path):
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState, PointCloud2

    from semsafe_ros.ros import convert as cv
    from semsafe_ros.ros.bag import iter_bag
    from semsafe_ros.safety.barrier import BarrierParams, SafetyBarrier
    bag = REPO / 'bags' / 'icl_livingroom1.mcap'
    run = tmp_path / 'run'
    # Half speed: the shared 2-core CI machine still lets the mapper fuse a fair share.
    r = subprocess.run(['bash', str(REPO / 'scripts' / 'replay.sh'), str(bag), '--summary',
                        str(run), '--rate', '0.5'], capture_output=True, text=True, timeout=240,
                       env=dict(os.environ))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    for name in ('gaussian_mapper', 'semantic_labeler', 'barrier_node', 'astar_planner',
                 'cbf_controller', 'recorder'):
        assert f'stopped {name} (exit 0)' in r.stdout, r.stdout
    s = json.loads((run / 'summary.json').read_text())
    # the map grows, labels arrive
    assert s['map']['grew'] and s['map']['gaussians_last'] > 2000
    assert s['labelled_map']['messages'] >= 2 and s['labelled_map']['fields_present']
    # (a loaded 2-core machine drops best-effort odometry: not every pose gets a state)
    assert s['barrier_state']['messages'] > 20 and s['barrier_state']['rejected'] == 0
    # commands from the 20 Hz timer, not only now and then, and never faster than it; the
    # lower bound is loose because a loaded CI machine delays timers (15 Hz was missed there)
    assert 8.0 < s['commands']['rate_hz'] < 25.0
    assert s['commands']['qp_solved'] > 20
    # barrier states equal an offline evaluation of the same recorded map at the same pose
    maps, states, qps = [], [], []
    for m in iter_bag(run / 'outputs.mcap', ['/map/labelled', '/barrier_state',
                                             '/cbf_qp/state']):
        if m.topic == '/map/labelled':
            maps.append((m.log_time_ns, cv.cloud_to_map(deserialize_message(m.data,
                                                                           PointCloud2))))
        elif m.topic == '/barrier_state':
            states.append((m.log_time_ns, cv.msg_to_barrier_state(
                deserialize_message(m.data, JointState))))
        else:
            qps.append(_qp(deserialize_message(m.data, JointState)))
    barriers = [(t, SafetyBarrier(g, BarrierParams())) for t, g in maps]
    used = []
    for t, st in states[::5]:
        # the map the node held: one recorded before, of the size the state reports (a new
        # map is indexed while the old one still answers, on a loaded machine for longer
        # than one map period, so it need not be the newest or the one before)
        older = [i for i, (tb, b) in enumerate(barriers) if tb <= t and b.total == st.total]
        assert older, f'a barrier state of a map of {st.total} Gaussians not recorded before it'
        hit = [i for i in older
               if abs(barriers[i][1].evaluate(st.eval_state[:3]).bound_low - st.h_s) < 1e-9]
        assert hit, 'a barrier state that matches no recorded map of its size'
        # the earliest map consistent with never going back (two maps can agree at a pose)
        later = [i for i in hit if not used or i >= used[-1]]
        assert later, f'back to an older map: {hit} after {used[-1]}'
        used.append(later[0])
    # the node moves on to new maps; how many states still use the previous map while the
    # next is indexed depends on the machine's load (78% used the newest at load 8, 55% at
    # load 5 beside other jobs), so that share is not asserted
    assert len(set(used)) >= 2, used
    # the safety row holds at every solved command; the rest are flagged stops/fallbacks
    for q in qps:
        if q['stop'] == 0 and q['ok'] == 1:
            assert q['safety_margin'] >= -1e-6
        elif q['stop'] == 0:
            assert q['fallback'] == 1


def test_node_killed_and_restarted(plant_map):
    """kill -9 the barrier node: the controller stops the car within its timeout and keeps
    running; a restarted barrier node gets the latched map and commands resume."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    from ros_harness import odom_msg
    from semsafe_ros.ros import convert as cv
    from semsafe_ros.ros.common import MAP_QOS
    params = str(REPO / 'config' / 'semsafe.yaml')
    env = dict(os.environ, PYTHONUNBUFFERED='1')

    def start(exe):
        return subprocess.Popen([str(BIN / exe), '--ros-args', '--params-file', params],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env=env)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('kill_probe', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    got = []
    node.create_subscription(JointState, 'cbf_qp/state',
                             lambda m: got.append((time.monotonic(), _qp(m))), 50)
    pub_map = node.create_publisher(type(cv.map_to_cloud(plant_map.subset(np.arange(3)), 0)),
                                    'map/labelled', MAP_QOS)
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Odometry
    pub_goal = node.create_publisher(PoseStamped, 'goal_pose', MAP_QOS)
    pub_odom = node.create_publisher(Odometry, 'odom', 10)
    sub = plant_map.subset(np.arange(0, len(plant_map), 4))
    pub_map.publish(cv.map_to_cloud(sub, 0.0, 'map'))
    pub_goal.publish(cv.make_pose_stamped(1.2, 0.0))
    stop = threading.Event()

    def feed():
        k = 0
        while not stop.is_set():
            pub_odom.publish(odom_msg(-1.0, 0.0, 0.0, 0.0, 0.0, 50.0 + k / 30))
            k += 1
            time.sleep(1 / 30)
    procs = {'barrier_node': start('barrier_node'), 'cbf_controller': start('cbf_controller')}
    th = threading.Thread(target=feed, daemon=True)
    th.start()

    def spin_until(pred, timeout):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            ex.spin_once(timeout_sec=0.05)
            if pred():
                return True
        return False
    try:
        assert spin_until(lambda: any(q['stop'] == 0 for _, q in got), 60), 'no live command'
        procs['barrier_node'].send_signal(signal.SIGKILL)
        procs['barrier_node'].wait(10)
        t_kill = time.monotonic()
        assert spin_until(lambda: any(q['stop'] == 1 and t > t_kill for t, q in got), 5)
        t_stop = next(t for t, q in got if q['stop'] == 1 and t > t_kill)
        assert t_stop - t_kill < 0.3 + 0.05 + 0.3  # barrier_timeout + a period + slack
        assert procs['cbf_controller'].poll() is None, 'the controller died with the barrier'
        procs['barrier_node'] = start('barrier_node')
        t_restart = time.monotonic()
        assert spin_until(lambda: any(q['stop'] == 0 and t > t_restart for t, q in got), 60), \
            'commands did not resume after the restart'
    finally:
        stop.set()
        th.join(2)
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        codes = {n: p.wait(20) for n, p in procs.items()}
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert codes['cbf_controller'] == 0 and codes['barrier_node'] == 0


def _children_alive(pids):
    alive = []
    for pid in pids:
        try:
            os.kill(pid, 0)
            alive.append(pid)
        except ProcessLookupError:
            pass
    return alive


def _default_sigint():
    # A shell cannot trap a signal ignored when it starts, and a suite run in the background
    # (nohup, `&` without job control) hands its children SIGINT ignored: give bringup.sh
    # the Ctrl-C a terminal would.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start_bringup(tmp_path):
    p = subprocess.Popen(['bash', str(REPO / 'scripts' / 'bringup.sh'), '--run-dir',
                          str(tmp_path / 'run')], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, preexec_fn=_default_sigint)
    pids, lines = {}, []
    while len(pids) < 5:
        line = p.stdout.readline()
        assert line, 'bringup ended early: ' + ''.join(lines)
        lines.append(line)
        if line.startswith('started '):
            name, pid = line.split()[1], int(line.split('pid ')[1].split(',')[0])
            pids[name] = pid
    return p, pids


def _wait_until_up(tmp_path, names, timeout=120.0):
    """Until every node logged '<name> up': a child still importing torch when SIGTERM comes
    dies by the signal (exit 143) before its handler exists, which is not what is tested."""
    deadline = time.monotonic() + timeout
    waiting = set(names)
    while waiting and time.monotonic() < deadline:
        for name in list(waiting):
            log = tmp_path / 'run' / 'logs' / f'{name}.log'
            if log.exists() and f'{name} up' in log.read_text(errors='replace'):
                waiting.discard(name)
        time.sleep(0.2)
    assert not waiting, f'not up after {timeout} s: {sorted(waiting)}'


def test_bringup_stops_every_child_on_ctrl_c(tmp_path):
    p, pids = _start_bringup(tmp_path)
    _wait_until_up(tmp_path, pids)
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 130
    assert not _children_alive(pids.values()), out
    for name in pids:
        assert f'stopped {name} (exit 0)' in out
        assert (tmp_path / 'run' / 'logs' / f'{name}.log').exists()


def test_bringup_stops_the_graph_when_a_node_dies(tmp_path):
    p, pids = _start_bringup(tmp_path)
    time.sleep(4)
    os.kill(pids['barrier_node'], signal.SIGKILL)
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 1
    assert 'barrier_node exited' in out
    assert not _children_alive(pids.values()), out
