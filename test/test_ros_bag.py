"""MCAP bags: writing, reading, the committed real bag, and play/record over DDS."""
import pathlib
import threading
import time

import numpy as np
import pytest

from semsafe_ros.ros import convert as cv
from semsafe_ros.ros.bag import BagMessage, bag_info, iter_bag, write_bag

REPO = pathlib.Path(__file__).resolve().parents[1]
ICL_BAG = REPO / 'bags' / 'icl_livingroom1.mcap'


def _odom_msgs(n=5, t0=10**18):
    from rclpy.serialization import serialize_message
    out = []
    for i in range(n):
        T = np.eye(4)
        T[0, 3] = 0.1 * i
        t = t0 + i * 10**8
        out.append(BagMessage('/odom', 'nav_msgs/msg/Odometry', t,
                              bytes(serialize_message(cv.make_odometry(T, 0.1, 0.0,
                                                                       cv.ns_to_stamp(t))))))
    return out


def test_write_read_round_trip_single_file(tmp_path):
    msgs = _odom_msgs()
    out = write_bag(tmp_path / 'x.mcap', msgs)
    assert out.is_file() and not any(p.is_dir() for p in tmp_path.iterdir())
    back = list(iter_bag(out))
    assert [m.data for m in back] == [m.data for m in msgs]
    assert [m.log_time_ns for m in back] == [m.log_time_ns for m in msgs]
    info = bag_info(out)
    assert info.topics['/odom'].count == 5 and info.topics['/odom'].msgtype == \
        'nav_msgs/msg/Odometry'
    # zstd chunk compression
    from mcap.reader import make_reader
    with open(out, 'rb') as f:
        summary = make_reader(f).get_summary()
    assert {c.compression for c in summary.chunk_indexes} == {'zstd'}


def test_directory_bag_and_ackermann_type(tmp_path):
    from rclpy.serialization import serialize_message
    cmd = cv.make_ackermann(0.1, 0.5)
    m = BagMessage('/drive', 'ackermann_msgs/msg/AckermannDriveStamped', 5,
                   bytes(serialize_message(cmd)))
    write_bag(tmp_path / 'dirbag', [m], latched=['/drive'])
    assert (tmp_path / 'dirbag' / 'metadata.yaml').exists()
    info = bag_info(tmp_path / 'dirbag')
    assert info.topics['/drive'].latched
    assert [x.data for x in iter_bag(tmp_path / 'dirbag')] == [m.data]


def test_bad_paths(tmp_path):
    with pytest.raises(FileNotFoundError):
        bag_info(tmp_path / 'none.mcap')
    (tmp_path / 'x.txt').write_text('hi')
    with pytest.raises(ValueError, match='not an .mcap'):
        bag_info(tmp_path / 'x.txt')
    with pytest.raises(ValueError, match='metadata.yaml'):
        bag_info(tmp_path)
    write_bag(tmp_path / 'a.mcap', _odom_msgs(1))
    with pytest.raises(ValueError, match='exists'):
        write_bag(tmp_path / 'a.mcap', _odom_msgs(1))


def test_committed_icl_bag_is_real_and_small():
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import CameraInfo, Image
    from nav_msgs.msg import Odometry
    total = sum(p.stat().st_size for p in (REPO / 'bags').glob('*.mcap'))
    assert total < 30e6
    info = bag_info(ICL_BAG)
    assert {t: i.count for t, i in info.topics.items()} == {
        '/camera/color/image_raw': 71, '/camera/depth/image_raw': 71,
        '/camera/camera_info': 71, '/odom': 211, '/goal_pose': 1}
    assert info.topics['/goal_pose'].latched
    seen = {}
    for m in iter_bag(ICL_BAG):
        if m.topic in seen:
            continue
        cls = {'/camera/color/image_raw': Image, '/camera/depth/image_raw': Image,
               '/camera/camera_info': CameraInfo, '/odom': Odometry}.get(m.topic)
        if cls:
            seen[m.topic] = deserialize_message(m.data, cls)
    depth, _ = cv.image_to_depth_m(seen['/camera/depth/image_raw'])
    assert depth.shape == (240, 320) and 0.5 < np.nanmedian(depth) < 6.0
    assert cv.image_to_rgb(seen['/camera/color/image_raw']).std() > 10  # a real picture
    cam = cv.camera_info_to_model(seen['/camera/camera_info'])
    assert cam.fx == pytest.approx(262.5) and cam.cx == pytest.approx(159.5)
    cv.odometry_to_state(seen['/odom'])


def test_make_bags_reproduces_the_committed_bag(tmp_path):
    """The generator script regenerates the same messages (bytes) as committed."""
    import subprocess
    import sys
    out = tmp_path / 'icl.mcap'
    r = subprocess.run([sys.executable, str(REPO / 'scripts' / 'make_bags.py'), 'icl',
                        '--out', str(out), '--frames', '12'], capture_output=True, text=True,
                       timeout=120)
    if r.returncode and 'not found' in r.stderr:
        pytest.skip(r.stderr)
    assert r.returncode == 0, r.stderr
    new = [m for m in iter_bag(out) if m.topic != '/goal_pose']
    old = [m for m in iter_bag(ICL_BAG)
           if m.log_time_ns <= new[-1].log_time_ns and m.topic != '/goal_pose']
    key = lambda m: (m.log_time_ns, m.topic)  # noqa: E731
    new, old = sorted(new, key=key), sorted(old, key=key)
    assert [key(m) for m in new] == [key(m) for m in old]
    from rclpy.serialization import deserialize_message
    from nav_msgs.msg import Odometry
    for a, b in zip(new, old):
        if a.topic == '/odom':  # float arithmetic of other libraries may move the last bit
            sa = cv.odometry_to_state(deserialize_message(a.data, Odometry))
            sb = cv.odometry_to_state(deserialize_message(b.data, Odometry))
            np.testing.assert_allclose(sa.pose, sb.pose, atol=1e-9)
            assert sa.v == pytest.approx(sb.v, abs=1e-9)
        else:  # images and camera info: the same message (CDR padding bytes are undefined)
            from sensor_msgs.msg import CameraInfo, Image
            cls = CameraInfo if a.topic.endswith('camera_info') else Image
            assert deserialize_message(a.data, cls) == deserialize_message(b.data, cls), a.topic


@pytest.mark.ros
def test_play_publishes_recorded_bytes_and_record_writes_them(tmp_path):
    """Player -> DDS -> recorder: the CDR bytes arrive unchanged, /clock follows the bag."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rosgraph_msgs.msg import Clock

    from semsafe_ros.ros.bag import BagPlayer, BagRecorder
    msgs = _odom_msgs(8)
    src = write_bag(tmp_path / 'src.mcap', msgs)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        pnode = rclpy.create_node('test_player', context=ctx)
        rnode = rclpy.create_node('test_recorder', context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(rnode)
        clocks = []
        rnode.create_subscription(Clock, '/clock', lambda m: clocks.append(
            cv.stamp_to_sec(m.clock)), 50)
        player = BagPlayer(pnode, src, rate=4.0, clock=True)
        # the recorder discovers the topic once the player's publisher exists
        rec = BagRecorder(rnode, tmp_path / 'rec.mcap', ['/odom'])
        t0 = time.monotonic()
        while rec.pending and time.monotonic() - t0 < 10:
            ex.spin_once(timeout_sec=0.05)
        assert not rec.pending
        # give DDS discovery a moment in both directions
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            ex.spin_once(timeout_sec=0.05)
        th = threading.Thread(target=player.play)
        th.start()
        t0 = time.monotonic()
        while (th.is_alive() or rec.counts.get('/odom', 0) < 8) and time.monotonic() - t0 < 10:
            ex.spin_once(timeout_sec=0.05)
        th.join()
        out = rec.close()
    finally:
        rclpy.try_shutdown(context=ctx)
    assert player.stats.published == 8
    got = [m.data for m in iter_bag(out)]
    assert got == [m.data for m in msgs]
    assert clocks and min(clocks) >= msgs[0].log_time_ns * 1e-9 - 1e-6
    assert max(clocks) <= msgs[-1].log_time_ns * 1e-9 + 1e-6


@pytest.mark.ros
def test_clock_flag_defers_to_a_recorded_clock(tmp_path):
    """A simulator's bag carries /clock in sim time; --clock must not add a second one from
    the log times (the two interleaved made /clock jump by the wall-clock epoch)."""
    import rclpy
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock

    from semsafe_ros.ros.bag import BagPlayer
    msgs = _odom_msgs(3)
    clock = [BagMessage('/clock', 'rosgraph_msgs/msg/Clock', m.log_time_ns,
                        bytes(serialize_message(Clock(clock=cv.ns_to_stamp(k * 10**8)))))
             for k, m in enumerate(msgs)]
    with_clock = write_bag(tmp_path / 'sim.mcap', sorted(msgs + clock, key=lambda m: m.log_time_ns))
    plain = write_bag(tmp_path / 'plain.mcap', msgs)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node('test_clock_player', context=ctx)
        assert BagPlayer(node, with_clock, clock=True)._clock_pub is None
        assert '/clock' in BagPlayer(node, with_clock, clock=True)._pubs   # replayed as recorded
        assert BagPlayer(node, plain, clock=True)._clock_pub is not None
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.mark.ros
def test_player_rejects_unknown_topics_and_bad_rate(tmp_path):
    import rclpy
    from semsafe_ros.ros.bag import BagPlayer
    src = write_bag(tmp_path / 'src.mcap', _odom_msgs(2))
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node('test_player2', context=ctx)
        with pytest.raises(ValueError, match='not in the bag'):
            BagPlayer(node, src, topics=['/nope'])
        with pytest.raises(ValueError, match='rate'):
            BagPlayer(node, src, rate=0.0)
    finally:
        rclpy.try_shutdown(context=ctx)


def test_cli_bag_info_and_errors(capsys):
    from semsafe_ros.cli import main
    assert main(['bag', 'info', str(ICL_BAG), '--json']) == 0
    assert '"/odom"' in capsys.readouterr().out
    assert main(['bag', 'play', '/no/such.mcap']) == 1
    assert 'bag not found' in capsys.readouterr().err
