"""What every semsafe node shares: QoS profiles, declared parameters, diagnostics, staleness."""
from __future__ import annotations

import bisect
import collections
import math
import time
from typing import Dict, Optional, Sequence

import numpy as np

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)

# Sensors: best effort, keep last 5 (REP 2003); a late frame is worth less than a new one.
SENSOR_QOS = qos_profile_sensor_data
# Sensors where only the newest sample matters (odometry into the barrier node).
LATEST_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                        reliability=ReliabilityPolicy.BEST_EFFORT,
                        durability=DurabilityPolicy.VOLATILE)
# Maps (and goals, plans): reliable, transient-local: a node that starts late gets the last one.
MAP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Barrier states and commands: reliable, shallow.
STATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)

_PTYPE = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}


def declare(node, name: str, default, description: str, lo=None, hi=None,
            read_only: bool = True):
    """Declare a parameter with a descriptor (and a range for numbers); return its value.

    ``default`` fixes the type; lists of floats/strings are typed arrays. A value
    from the params file outside the range makes rclpy refuse it at start-up.
    Parameters are read-only by default: every node reads its settings once at
    start-up, so ``ros2 param set`` is refused rather than reported done and ignored.
    """
    d = ParameterDescriptor(description=description, read_only=read_only)
    if isinstance(default, bool):
        d.type = ParameterType.PARAMETER_BOOL
    elif isinstance(default, int):
        d.type = ParameterType.PARAMETER_INTEGER
        if lo is not None or hi is not None:
            d.integer_range = [IntegerRange(from_value=int(lo if lo is not None else -2**31),
                                            to_value=int(hi if hi is not None else 2**31 - 1),
                                            step=0)]
    elif isinstance(default, float):
        d.type = ParameterType.PARAMETER_DOUBLE
        if lo is not None or hi is not None:
            d.floating_point_range = [FloatingPointRange(
                from_value=float(lo if lo is not None else -1e308),
                to_value=float(hi if hi is not None else 1e308), step=0.0)]
    elif isinstance(default, str):
        d.type = ParameterType.PARAMETER_STRING
    elif isinstance(default, (list, tuple)):
        if all(isinstance(v, str) for v in default) and default:
            d.type = ParameterType.PARAMETER_STRING_ARRAY
        else:
            d.type = ParameterType.PARAMETER_DOUBLE_ARRAY
            default = [float(v) for v in default]
    else:
        raise TypeError(f'unsupported parameter default for {name}: {default!r}')
    return node.declare_parameter(name, default, d).value


class RateMeter:
    """Messages per second over a sliding window (monotonic clock)."""

    def __init__(self, window_s: float = 5.0):
        self.window = window_s
        self.t = collections.deque()

    def tick(self, now: Optional[float] = None):
        now = time.monotonic() if now is None else now
        self.t.append(now)
        while self.t and now - self.t[0] > self.window:
            self.t.popleft()

    def rate(self) -> float:
        if len(self.t) < 2:
            return 0.0
        span = self.t[-1] - self.t[0]
        return (len(self.t) - 1) / span if span > 0 else 0.0


class LatencyStats:
    """Median/p99/max of the last ``n`` samples (milliseconds)."""

    def __init__(self, n: int = 500):
        self.v = collections.deque(maxlen=n)

    def add(self, ms: float):
        if math.isfinite(ms):
            self.v.append(float(ms))

    def summary(self) -> Dict[str, float]:
        if not self.v:
            return {'median': float('nan'), 'p99': float('nan'), 'max': float('nan')}
        a = np.asarray(self.v)
        return {'median': float(np.median(a)), 'p99': float(np.percentile(a, 99)),
                'max': float(a.max())}


class Watchdog:
    """Age of the last receipt of each input on the monotonic clock.

    Receipt time, not header stamps: a replayed bag keeps its recorded stamps,
    and a stale stream is one that stopped arriving.
    """

    def __init__(self, timeouts: Dict[str, float]):
        self.timeouts = dict(timeouts)
        self.last: Dict[str, float] = {}

    def feed(self, name: str):
        self.last[name] = time.monotonic()

    def age(self, name: str) -> float:
        t = self.last.get(name)
        return math.inf if t is None else time.monotonic() - t

    def stale(self) -> Sequence[str]:
        return [n for n, to in self.timeouts.items() if self.age(n) > to]


class OdomHistory:
    """Recent odometry poses sorted by stamp, for matching camera frames to poses.

    Keeps the newest ``keep`` samples. A stamp more than ``jump_back`` seconds before the
    newest one means the clock went back (a bag looped, the simulator restarted): the old
    samples are dropped, since trimming from the oldest would otherwise throw away the new
    ones and keep the stale ones for good.
    """

    def __init__(self, keep: int = 600, jump_back: float = 2.0):
        self.keep, self.jump_back = int(keep), float(jump_back)
        self.t: list = []
        self.T: list = []

    def add(self, stamp: float, T) -> bool:
        """Insert a sample; True when it cleared the history (the clock went back)."""
        cleared = bool(self.t) and stamp < self.t[-1] - self.jump_back
        if cleared:
            self.t.clear()
            self.T.clear()
        k = bisect.bisect(self.t, stamp)
        self.t.insert(k, stamp)
        self.T.insert(k, T)
        if len(self.t) > self.keep:
            n = len(self.t) - self.keep + self.keep // 6   # trim in batches, oldest first
            del self.t[:n], self.T[:n]
        return cleared

    def nearest(self, stamp: float) -> int:
        """Index of the sample closest in time to ``stamp`` (the earlier on a tie); the
        history must not be empty."""
        k = bisect.bisect_left(self.t, stamp)
        if k == len(self.t) or (k > 0 and stamp - self.t[k - 1] <= self.t[k] - stamp):
            return k - 1
        return k

    def __len__(self) -> int:
        return len(self.t)


class Diagnostics:
    """One DiagnosticStatus per node on /diagnostics, published at ``period`` seconds."""

    OK, WARN, ERROR, STALE = (DiagnosticStatus.OK, DiagnosticStatus.WARN,
                              DiagnosticStatus.ERROR, DiagnosticStatus.STALE)

    def __init__(self, node, period: float = 1.0):
        self.node = node
        self.pub = node.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.values: Dict[str, str] = {}
        self.level, self.message = self.OK, 'starting'
        self.counters: Dict[str, int] = collections.defaultdict(int)
        self.timer = node.create_timer(period, self.publish)

    def set(self, key: str, value):
        if isinstance(value, float):
            value = f'{value:.4g}'
        self.values[key] = str(value)

    def count(self, key: str, n: int = 1):
        self.counters[key] += n

    def status(self, level, message: str):
        self.level, self.message = level, message

    def publish(self):
        st = DiagnosticStatus()
        st.level = self.level
        st.name = f'semsafe: {self.node.get_name()}'
        st.hardware_id = 'semsafe_ros'
        st.message = self.message
        vals = dict(self.values)
        vals.update({k: str(v) for k, v in self.counters.items()})
        st.values = [KeyValue(key=k, value=v) for k, v in sorted(vals.items())]
        msg = DiagnosticArray()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.status = [st]
        self.pub.publish(msg)


class Throttle:
    """Log a recurring problem once per ``period`` seconds per key, with a repeat count."""

    def __init__(self, logger, period: float = 2.0):
        self.logger, self.period = logger, period
        self.last: Dict[str, float] = {}
        self.suppressed: Dict[str, int] = collections.defaultdict(int)

    def __call__(self, level: str, key: str, text: str):
        now = time.monotonic()
        if now - self.last.get(key, -math.inf) < self.period:
            self.suppressed[key] += 1
            return
        n = self.suppressed.pop(key, 0)
        self.last[key] = now
        text += f' (x{n + 1} since last report)' if n else ''
        # One call site per severity: rclpy refuses a call site whose severity changes.
        if level == 'error':
            self.logger.error(text)
        elif level == 'warn':
            self.logger.warning(text)
        else:
            self.logger.info(text)


def extrinsic_matrix(vals: Sequence[float]) -> np.ndarray:
    """[tx, ty, tz, qw, qx, qy, qz] -> 4x4 base_T_camera (optical)."""
    from .convert import quat_to_matrix
    v = [float(x) for x in vals]
    if len(v) != 7 or not all(math.isfinite(x) for x in v):
        raise ValueError(f'camera_extrinsic must be 7 finite numbers [tx,ty,tz,qw,qx,qy,qz], '
                         f'got {vals}')
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(v[3], v[4], v[5], v[6])
    T[:3, 3] = v[:3]
    return T


# base_link (x forward, z up) -> optical (z forward, y down): the usual forward camera.
OPTICAL_EXTRINSIC = [0.0, 0.0, 0.0, 0.5, -0.5, 0.5, -0.5]
