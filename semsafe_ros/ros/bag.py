"""MCAP bag play and record without ros2cli/rosbag2_py.

Play publishes the recorded CDR bytes as they are (rclpy's ``publish`` takes
serialised bytes), paced by the recorded log times; record subscribes with
``raw=True`` and writes those bytes with rosbags' MCAP writer (zstd chunks).

A bag is either a single ``.mcap`` file (what ``bags/`` holds and Foxglove
opens) or a rosbag2 directory with ``metadata.yaml`` (what ``ros2 bag record``
writes); both are read. Writing to ``X.mcap`` gives a single file.
"""
from __future__ import annotations

import pathlib
import queue
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass, field
from typing import Dict, Iterable, Iterator, Optional, Sequence

# Not in rosbags' built-in Jazzy store (ackermann_msgs is not a core package).
_EXTRA_MSGS = {
    'ackermann_msgs/msg/AckermannDrive': (
        'float32 steering_angle\nfloat32 steering_angle_velocity\nfloat32 speed\n'
        'float32 acceleration\nfloat32 jerk\n'),
    'ackermann_msgs/msg/AckermannDriveStamped': (
        'std_msgs/Header header\nackermann_msgs/AckermannDrive drive\n'),
}

_TYPESTORE = None


def typestore():
    """rosbags' ROS 2 Jazzy type store plus the message types this package publishes."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
        ts = get_typestore(Stores.ROS2_JAZZY)
        add = {}
        for name, text in _EXTRA_MSGS.items():
            add.update(get_types_from_msg(text, name))
        ts.register(add)
        _TYPESTORE = ts
    return _TYPESTORE


@dataclass
class TopicInfo:
    topic: str
    msgtype: str
    count: int = 0
    latched: bool = False  # offered transient-local durability when recorded


@dataclass
class BagInfo:
    path: str
    topics: Dict[str, TopicInfo]
    start_ns: int
    end_ns: int
    messages: int

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) * 1e-9


@dataclass
class BagMessage:
    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes


def _is_latched_qos_yaml(text: str) -> bool:
    t = (text or '').lower()
    return 'transient_local' in t or 'durability: 1\n' in t + '\n'


def _check_path(path) -> pathlib.Path:
    p = pathlib.Path(path)
    if not p.exists():
        raise FileNotFoundError(f'bag not found: {p}')
    if p.is_dir() and not (p / 'metadata.yaml').exists():
        raise ValueError(f'{p} is a directory without metadata.yaml, not a rosbag2 bag')
    if p.is_file() and p.suffix != '.mcap':
        raise ValueError(f'{p} is not an .mcap file (only MCAP bags are supported)')
    return p


def bag_info(path) -> BagInfo:
    p = _check_path(path)
    if p.is_file():
        from mcap.reader import make_reader
        with open(p, 'rb') as f:
            summary = make_reader(f).get_summary()
        if summary is None or summary.statistics is None:
            raise ValueError(f'{p} has no MCAP summary (truncated recording?)')
        topics = {}
        counts = summary.statistics.channel_message_counts
        for cid, ch in summary.channels.items():
            schema = summary.schemas.get(ch.schema_id)
            topics[ch.topic] = TopicInfo(
                ch.topic, schema.name if schema else '', int(counts.get(cid, 0)),
                _is_latched_qos_yaml(ch.metadata.get('offered_qos_profiles', '')))
        st = summary.statistics
        return BagInfo(str(p), topics, int(st.message_start_time), int(st.message_end_time),
                       int(st.message_count))
    from rosbags.rosbag2 import Reader
    from rosbags.interfaces import QosDurability
    with Reader(p) as r:
        topics = {}
        for c in r.connections:
            qos = getattr(c.ext, 'offered_qos_profiles', []) or []
            latched = any(q.durability == QosDurability.TRANSIENT_LOCAL for q in qos
                          if hasattr(q, 'durability'))
            ti = topics.setdefault(c.topic, TopicInfo(c.topic, c.msgtype, 0, latched))
            ti.count += c.msgcount
        return BagInfo(str(p), topics, int(r.start_time), int(r.end_time), int(r.message_count))


def iter_bag(path, topics: Optional[Sequence[str]] = None) -> Iterator[BagMessage]:
    """Messages in log-time order, as raw CDR bytes."""
    p = _check_path(path)
    want = set(topics) if topics else None
    if p.is_file():
        from mcap.reader import make_reader
        with open(p, 'rb') as f:
            reader = make_reader(f)
            for schema, channel, message in reader.iter_messages(
                    topics=list(want) if want else None, log_time_order=True):
                if channel.message_encoding != 'cdr':
                    continue
                yield BagMessage(channel.topic, schema.name if schema else '',
                                 int(message.log_time), bytes(message.data))
        return
    from rosbags.rosbag2 import Reader
    with Reader(p) as r:
        conns = [c for c in r.connections if want is None or c.topic in want]
        for conn, t, data in r.messages(connections=conns):
            yield BagMessage(conn.topic, conn.msgtype, int(t), bytes(data))


class BagWriter:
    """MCAP writer with zstd chunk compression; ``X.mcap`` becomes one file."""

    def __init__(self, out):
        from rosbags.rosbag2 import Writer
        from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
        self.out = pathlib.Path(out)
        if self.out.exists():
            raise ValueError(f'{self.out} exists; refusing to overwrite a bag')
        self.single_file = self.out.suffix == '.mcap'
        if self.single_file:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            self._tmp = pathlib.Path(tempfile.mkdtemp(prefix='.bag-', dir=self.out.parent))
            bagdir = self._tmp / 'bag'
        else:
            self._tmp = None
            bagdir = self.out
        self._writer = Writer(bagdir, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._writer.open()
        self._bagdir = bagdir
        self._conns = {}
        self._lock = threading.Lock()
        self.count = 0

    def add_topic(self, topic: str, msgtype: str, latched: bool = False):
        from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                        QosReliability, QosTime)
        if topic in self._conns:
            return self._conns[topic]
        zero = QosTime(0, 0)
        qos = Qos(QosHistory.KEEP_LAST, 1 if latched else 10, QosReliability.RELIABLE,
                  QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
                  zero, zero, QosLiveliness.AUTOMATIC, zero, False)
        with self._lock:
            conn = self._writer.add_connection(topic, msgtype, typestore=typestore(),
                                               offered_qos_profiles=[qos])
            self._conns[topic] = conn
        return conn

    def write(self, topic: str, t_ns: int, data: bytes):
        with self._lock:
            if self._writer is None:
                return
            self._writer.write(self._conns[topic], int(t_ns), bytes(data))
            self.count += 1

    def close(self) -> pathlib.Path:
        with self._lock:
            if self._writer is None:
                return self.out
            self._writer.close()
            self._writer = None
        if self.single_file:
            files = sorted(self._bagdir.glob('*.mcap'))
            if len(files) != 1:
                raise RuntimeError(f'expected one .mcap in {self._bagdir}, found {files}')
            shutil.move(str(files[0]), str(self.out))
            shutil.rmtree(self._tmp, ignore_errors=True)
        return self.out

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_bag(out, messages: Iterable[BagMessage], latched: Sequence[str] = ()) -> pathlib.Path:
    """Write (topic, type, time, CDR) messages to an MCAP bag."""
    with BagWriter(out) as w:
        for m in messages:
            if m.topic not in w._conns:
                w.add_topic(m.topic, m.msgtype, m.topic in latched)
            w.write(m.topic, m.log_time_ns, m.data)
    return pathlib.Path(out)


# --------------------------------------------------------------------------- ROS side


def _qos(latched: bool, depth: int = 10):
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1 if latched else depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


@dataclass
class PlayStats:
    published: int = 0
    loops: int = 0
    per_topic: Dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0


class BagPlayer:
    """Publish a bag's raw messages on ``node``, paced by the recorded log times."""

    def __init__(self, node, path, rate: float = 1.0, topics: Optional[Sequence[str]] = None,
                 loop: bool = False, clock: bool = False, remap: Optional[Dict[str, str]] = None):
        from .convert import message_class
        if not rate > 0:
            raise ValueError(f'--rate must be positive, got {rate}')
        self.node, self.path, self.rate, self.loop, self.clock = node, path, rate, loop, clock
        self.info = bag_info(path)
        if topics:
            unknown = [t for t in topics if t not in self.info.topics]
            if unknown:
                raise ValueError(f'topics not in the bag: {unknown} (bag has '
                                 f'{sorted(self.info.topics)})')
        self.topics = list(topics) if topics else sorted(self.info.topics)
        self.remap = dict(remap or {})
        self._pubs = {}
        for t in self.topics:
            ti = self.info.topics[t]
            self._pubs[t] = node.create_publisher(message_class(ti.msgtype),
                                                  self.remap.get(t, t), _qos(ti.latched))
        self._clock_pub = None
        if clock and '/clock' in self.topics:
            # A recorded /clock (a simulator's) is the time the messages' stamps are in; a
            # second one from the log times would interleave with it and jump back and forth.
            clock = self.clock = False
            node.get_logger().info('the bag has its own /clock: replaying it (--clock adds '
                                   'none from the log times)')
        if clock:
            from rosgraph_msgs.msg import Clock
            self._clock_pub = node.create_publisher(Clock, '/clock', 10)
        self._stop = threading.Event()
        self._last_clock = -1
        self.stats = PlayStats()

    def stop(self):
        self._stop.set()

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Give discovery a moment so the first messages are not lost."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout and not self._stop.is_set():
            if any(p.get_subscription_count() > 0 for p in self._pubs.values()):
                return True
            time.sleep(0.05)
        return False

    def _publish_clock(self, t_ns: int):
        from rosgraph_msgs.msg import Clock
        from .convert import ns_to_stamp
        if t_ns <= self._last_clock:
            return  # /clock never runs backwards
        self._last_clock = t_ns
        self._clock_pub.publish(Clock(clock=ns_to_stamp(t_ns)))

    def _sleep_until(self, wall_target: float, bag_t0: int, wall_t0: float, next_ns: int):
        # Sleep in short slices so Ctrl-C and /clock stay responsive.
        while not self._stop.is_set():
            dt = wall_target - time.monotonic()
            if dt <= 0:
                return
            time.sleep(min(dt, 0.01))
            if self._clock_pub is not None:
                bag_now = bag_t0 + int((time.monotonic() - wall_t0) * self.rate * 1e9)
                self._publish_clock(min(bag_now, next_ns - 1))

    def _prefetch(self, q, done):
        # Chunk decompression (tens of ms for image chunks) happens here, not between sends.
        try:
            for m in iter_bag(self.path, self.topics):
                while not self._stop.is_set():
                    try:
                        q.put(m, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if self._stop.is_set():
                    break
        except Exception as e:  # surfaced by play()
            done.append(e)
        finally:
            q.put(None)

    def play(self) -> PlayStats:
        t_start = time.monotonic()
        while not self._stop.is_set():
            q, err = queue.Queue(maxsize=256), []
            self._last_clock = -1  # a new loop starts the clock again
            reader = threading.Thread(target=self._prefetch, args=(q, err), daemon=True)
            reader.start()
            wall_t0, bag_t0 = None, None
            while not self._stop.is_set():
                m = q.get()
                if m is None:
                    break
                if bag_t0 is None:
                    wall_t0, bag_t0 = time.monotonic(), m.log_time_ns
                target = wall_t0 + (m.log_time_ns - bag_t0) * 1e-9 / self.rate
                self._sleep_until(target, bag_t0, wall_t0, m.log_time_ns)
                if self._stop.is_set():
                    break
                if self._clock_pub is not None:
                    self._publish_clock(m.log_time_ns)
                self._pubs[m.topic].publish(m.data)
                self.stats.published += 1
                self.stats.per_topic[m.topic] = self.stats.per_topic.get(m.topic, 0) + 1
            reader.join(timeout=1.0)
            if err:
                raise ValueError(f'reading {self.path} failed: {err[0]}')
            self.stats.loops += 1
            if not self.loop:
                break
        self.stats.wall_s = time.monotonic() - t_start
        return self.stats


class BagRecorder:
    """Record ``topics`` from the graph as raw CDR into an MCAP bag.

    Topic types (and whether the publishers are transient-local) come from
    graph discovery; topics that are not there yet are retried on a timer.
    """

    def __init__(self, node, out, topics: Sequence[str]):
        from rclpy.qos import DurabilityPolicy
        if not topics:
            raise ValueError('give at least one topic to record (--topics)')
        self.node = node
        self.writer = BagWriter(out)
        self.pending = [node.resolve_topic_name(t) for t in topics]
        self._subs = {}
        self._durability = DurabilityPolicy
        self.counts: Dict[str, int] = {}
        self._timer = node.create_timer(0.2, self._discover)
        self._discover()

    def _discover(self):
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from .convert import message_class
        if not self.pending:
            return
        known = dict(self.node.get_topic_names_and_types())
        for topic in list(self.pending):
            types = known.get(topic)
            if not types:
                continue
            pubs = self.node.get_publishers_info_by_topic(topic)
            if not pubs:
                continue
            latched = all(p.qos_profile.durability == self._durability.TRANSIENT_LOCAL
                          for p in pubs)
            msgtype = types[0]
            try:
                cls = message_class(msgtype)
            except ValueError as e:
                self.node.get_logger().error(f'cannot record {topic}: {e}')
                self.pending.remove(topic)
                continue
            self.writer.add_topic(topic, msgtype, latched)
            if latched:
                qos = _qos(True)
            else:
                # Best effort matches reliable and best-effort publishers alike.
                qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)
            self._subs[topic] = self.node.create_subscription(
                cls, topic, lambda data, t=topic: self._on_msg(t, data), qos, raw=True)
            self.pending.remove(topic)
            self.node.get_logger().info(f'recording {topic} [{msgtype}]'
                                        + (' (latched)' if latched else ''))

    def _on_msg(self, topic: str, data: bytes):
        self.writer.write(topic, self.node.get_clock().now().nanoseconds, data)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def close(self) -> pathlib.Path:
        for s in self._subs.values():
            self.node.destroy_subscription(s)
        self._subs.clear()
        self._timer.cancel()
        return self.writer.close()
