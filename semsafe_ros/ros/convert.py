"""Messages <-> numpy arrays and library types: the one place that knows ROS field layouts.

Everything here validates what it receives and raises ``ValueError`` with a
message that names the topic's problem (wrong encoding, truncated data,
non-finite numbers); the nodes turn that into a log line and a diagnostic,
never a crash.

The barrier state travels as a ``sensor_msgs/JointState`` (a standard, stamped
and self-describing type): ``name`` lists the quantities of
:data:`BARRIER_STATE_NAMES` in that order and ``position`` holds their values;
``header.stamp`` is the stamp of the odometry it was evaluated at and
``header.frame_id`` the map frame. See docs/ros.md.
"""
from __future__ import annotations

import importlib
import math
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped, TwistStamped
from nav_msgs.msg import Odometry, Path
from sensor_msgs.msg import CameraInfo, Image, JointState, PointCloud2, PointField
from std_msgs.msg import Header

from ..map.cloud import CloudField, decode_cloud, encode_cloud
from ..map.gaussians import GaussianMap

# --------------------------------------------------------------------------- time


def stamp_to_sec(stamp) -> float:
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def sec_to_stamp(t: float) -> Time:
    t = max(0.0, float(t))
    sec = int(math.floor(t))
    nsec = int(round((t - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return Time(sec=sec, nanosec=nsec)


def ns_to_stamp(ns: int) -> Time:
    ns = max(0, int(ns))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def make_header(stamp, frame_id: str) -> Header:
    h = Header()
    h.stamp = stamp if isinstance(stamp, Time) else sec_to_stamp(stamp)
    h.frame_id = frame_id
    return h


def message_class(type_name: str):
    """'sensor_msgs/msg/Image' (or 'sensor_msgs/Image') -> the generated Python class."""
    parts = type_name.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f'not a ROS message type name: {type_name!r}')
    try:
        return getattr(importlib.import_module(f'{parts[0]}.{parts[1]}'), parts[2])
    except (ImportError, AttributeError):
        raise ValueError(f'message type {type_name!r} is not installed') from None


# --------------------------------------------------------------------------- images

# Poses, goals and paths farther than this from their frame's origin are refused: finite but
# absurd coordinates (a unit mix-up, an uninitialised field) would otherwise overflow the
# barrier's squared distances or ask the planner for an enormous grid.
MAX_COORD = 1e6    # [m]


def _check_coords(what: str, vals) -> None:
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f'{what} has non-finite numbers')
    far = max((abs(v) for v in vals), default=0.0)
    if far > MAX_COORD:
        raise ValueError(f'{what} has a coordinate of {far:.3g} m, beyond {MAX_COORD:.0e} m '
                         'of the frame origin')


def check_frame(what: str, msg, expected: str) -> None:
    """Refuse a message stamped in another frame (this package does no tf lookups); an
    empty frame_id is taken to be ``expected``."""
    got = msg.header.frame_id
    if got and got != expected:
        raise ValueError(f'{what} is in frame {got!r}, not {expected!r} (no tf lookup here: '
                         'transform it before publishing)')


# encoding -> (numpy dtype, channels)
IMAGE_ENCODINGS = {
    'rgb8': (np.uint8, 3), 'bgr8': (np.uint8, 3), 'mono8': (np.uint8, 1),
    'mono16': (np.uint16, 1), '16UC1': (np.uint16, 1), '32FC1': (np.float32, 1),
    '8UC1': (np.uint8, 1),
}


def image_to_array(msg: Image, allowed: Optional[Sequence[str]] = None) -> np.ndarray:
    """Image -> (H, W) or (H, W, 3) array in the message's encoding (a copy, native order)."""
    enc = msg.encoding
    if enc not in IMAGE_ENCODINGS:
        raise ValueError(f'unsupported image encoding {enc!r}')
    if allowed is not None and enc not in allowed:
        raise ValueError(f'image encoding {enc!r} not accepted here (expected one of '
                         f'{list(allowed)})')
    dtype, ch = IMAGE_ENCODINGS[enc]
    h, w = int(msg.height), int(msg.width)
    if h <= 0 or w <= 0:
        raise ValueError(f'image has size {w}x{h}')
    item = np.dtype(dtype).itemsize
    row = w * ch * item
    step = int(msg.step)
    if step < row:
        raise ValueError(f'image step {step} is less than width*channels*size = {row}')
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, (bytes, bytearray,
                                                                      memoryview, np.ndarray))
                         else msg.data, dtype=np.uint8)
    if data.size < step * h:
        raise ValueError(f'image data has {data.size} bytes, expected {step * h} '
                         f'({h} rows x step {step})')
    rows = data[:step * h].reshape(h, step)[:, :row]
    dt = np.dtype(dtype).newbyteorder('>' if msg.is_bigendian else '<')
    arr = np.ascontiguousarray(rows).view(dt).reshape((h, w, ch) if ch > 1 else (h, w))
    return arr.astype(dtype, copy=True)


def image_to_rgb(msg: Image) -> np.ndarray:
    """Colour image (rgb8, bgr8 or mono8) -> (H, W, 3) uint8 RGB."""
    arr = image_to_array(msg, ('rgb8', 'bgr8', 'mono8'))
    if msg.encoding == 'bgr8':
        return np.ascontiguousarray(arr[..., ::-1])
    if msg.encoding == 'mono8':
        return np.repeat(arr[..., None], 3, axis=2)
    return arr


def image_to_depth_m(msg: Image, depth_scale: float = 1000.0) -> Tuple[np.ndarray, float]:
    """Depth image (16UC1 or mono16 in 1/depth_scale m, or 32FC1 in m) -> float32 metres.

    Invalid pixels (0, NaN, inf, negative) come back as NaN, the convention of
    semsafe_ros.mapping (frames.depth_to_metres). Also returns the invalid fraction.
    """
    arr = image_to_array(msg, ('16UC1', 'mono16', '32FC1'))
    if msg.encoding == '32FC1':
        d = arr.astype(np.float32)
    else:
        d = arr.astype(np.float32) / np.float32(depth_scale)
    bad = ~np.isfinite(d) | (d <= 0)
    d[bad] = np.nan
    return d, float(bad.mean())


def array_to_image(arr: np.ndarray, encoding: str, stamp=None, frame_id: str = '') -> Image:
    if encoding not in IMAGE_ENCODINGS:
        raise ValueError(f'unsupported image encoding {encoding!r}')
    dtype, ch = IMAGE_ENCODINGS[encoding]
    a = np.ascontiguousarray(arr, dtype=np.dtype(dtype).newbyteorder('<'))
    if (ch == 1 and a.ndim != 2) or (ch > 1 and (a.ndim != 3 or a.shape[2] != ch)):
        raise ValueError(f'array of shape {a.shape} does not fit encoding {encoding!r}')
    msg = Image()
    msg.header = make_header(stamp if stamp is not None else Time(), frame_id)
    msg.height, msg.width = int(a.shape[0]), int(a.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = int(a.shape[1] * ch * a.itemsize)
    msg.data = a.tobytes()
    return msg


# --------------------------------------------------------------------------- camera


@dataclass
class CameraModel:
    """Pinhole intrinsics as carried by CameraInfo (distortion must be zero)."""
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


MIN_FOCAL_PX, MAX_FOCAL_PX = 1.0, 1e5


def camera_info_to_model(msg: CameraInfo) -> CameraModel:
    k = np.asarray(msg.k, dtype=float)
    if k.shape != (9,) or not np.all(np.isfinite(k)):
        raise ValueError('CameraInfo K is not 9 finite numbers')
    fx, fy, cx, cy = k[0], k[4], k[2], k[5]
    if fx <= 0 or fy <= 0 or msg.width <= 0 or msg.height <= 0:
        raise ValueError(f'CameraInfo has fx={fx}, fy={fy}, size {msg.width}x{msg.height}')
    # A focal length below a pixel or a principal point far outside the image is not a
    # camera (an unset or mis-scaled K): back-projected points would land kilometres away.
    if not (MIN_FOCAL_PX <= fx <= MAX_FOCAL_PX and MIN_FOCAL_PX <= fy <= MAX_FOCAL_PX):
        raise ValueError(f'CameraInfo focal lengths fx={fx:.3g}, fy={fy:.3g} px are outside '
                         f'[{MIN_FOCAL_PX}, {MAX_FOCAL_PX:.0e}]')
    if not (-msg.width <= cx <= 2 * msg.width and -msg.height <= cy <= 2 * msg.height):
        raise ValueError(f'CameraInfo principal point ({cx:.3g}, {cy:.3g}) is far outside the '
                         f'{msg.width}x{msg.height} image')
    d = np.asarray(msg.d, dtype=float)
    if d.size and np.any(np.abs(d) > 1e-9):
        raise ValueError('CameraInfo has non-zero distortion; rectify the images first')
    return CameraModel(int(msg.width), int(msg.height), float(fx), float(fy), float(cx),
                       float(cy))


def to_pinhole(model: CameraModel):
    """CameraModel -> semsafe_ros.render.camera.PinholeCamera (the renderer's own type)."""
    from ..render.camera import PinholeCamera
    return PinholeCamera(width=model.width, height=model.height, fx=model.fx, fy=model.fy,
                         cx=model.cx, cy=model.cy)


def make_camera_info(model: CameraModel, stamp=None, frame_id: str = '') -> CameraInfo:
    msg = CameraInfo()
    msg.header = make_header(stamp if stamp is not None else Time(), frame_id)
    msg.width, msg.height = model.width, model.height
    msg.distortion_model = 'plumb_bob'
    msg.d = [0.0] * 5
    msg.k = [model.fx, 0.0, model.cx, 0.0, model.fy, model.cy, 0.0, 0.0, 1.0]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    msg.p = [model.fx, 0.0, model.cx, 0.0, 0.0, model.fy, model.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return msg


# --------------------------------------------------------------------------- poses


def quat_to_matrix(w, x, y, z) -> np.ndarray:
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError('orientation quaternion is zero or not finite')
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def matrix_to_quat(R: np.ndarray) -> Tuple[float, float, float, float]:
    from ..map.gaussians import rotmat_to_quat
    q = rotmat_to_quat(np.asarray(R, dtype=float)[None])[0]
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


@dataclass
class OdomState:
    """Planar robot state from nav_msgs/Odometry (yaw about the world z axis)."""
    x: float
    y: float
    z: float
    yaw: float
    v: float          # forward speed in the body frame
    omega: float      # yaw rate
    stamp: float      # header stamp, seconds
    pose: np.ndarray  # (4, 4) base-to-world

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z])


def odometry_to_state(msg: Odometry) -> OdomState:
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    t = msg.twist.twist
    vals = [p.x, p.y, p.z, q.w, q.x, q.y, q.z, t.linear.x, t.angular.z]
    if not all(math.isfinite(v) for v in vals):
        raise ValueError('Odometry has non-finite pose or twist')
    _check_coords('Odometry position', [p.x, p.y, p.z])
    R = quat_to_matrix(q.w, q.x, q.y, q.z)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, (p.x, p.y, p.z)
    yaw = math.atan2(R[1, 0], R[0, 0])
    return OdomState(p.x, p.y, p.z, yaw, float(t.linear.x), float(t.angular.z),
                     stamp_to_sec(msg.header.stamp), T)


def make_odometry(T: np.ndarray, v: float, omega: float, stamp, frame_id: str = 'map',
                  child_frame_id: str = 'base_link') -> Odometry:
    msg = Odometry()
    msg.header = make_header(stamp, frame_id)
    msg.child_frame_id = child_frame_id
    w, x, y, z = matrix_to_quat(T[:3, :3])
    pp = msg.pose.pose
    pp.position.x, pp.position.y, pp.position.z = (float(c) for c in T[:3, 3])
    pp.orientation.w, pp.orientation.x, pp.orientation.y, pp.orientation.z = w, x, y, z
    msg.twist.twist.linear.x = float(v)
    msg.twist.twist.angular.z = float(omega)
    return msg


def pose_to_xyz_yaw(msg: PoseStamped) -> np.ndarray:
    p, q = msg.pose.position, msg.pose.orientation
    vals = [p.x, p.y, p.z, q.w, q.x, q.y, q.z]
    if not all(math.isfinite(v) for v in vals):
        raise ValueError('PoseStamped has non-finite numbers')
    _check_coords('PoseStamped position', [p.x, p.y, p.z])
    if abs(q.w) + abs(q.x) + abs(q.y) + abs(q.z) < 1e-9:
        yaw = 0.0  # an unset orientation: a position goal
    else:
        R = quat_to_matrix(q.w, q.x, q.y, q.z)
        yaw = math.atan2(R[1, 0], R[0, 0])
    return np.array([p.x, p.y, p.z, yaw])


def make_pose_stamped(x, y, z=0.0, yaw=0.0, stamp=None, frame_id='map') -> PoseStamped:
    msg = PoseStamped()
    msg.header = make_header(stamp if stamp is not None else Time(), frame_id)
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = float(x), float(y), float(z)
    msg.pose.orientation.w = math.cos(yaw / 2)
    msg.pose.orientation.z = math.sin(yaw / 2)
    return msg


# --------------------------------------------------------------------------- paths


def path_to_array(msg: Path) -> np.ndarray:
    """Path -> (N, 3) positions; raises on non-finite points."""
    pts = np.array([[ps.pose.position.x, ps.pose.position.y, ps.pose.position.z]
                    for ps in msg.poses], dtype=float).reshape(-1, 3)
    if not np.all(np.isfinite(pts)):
        raise ValueError('Path has non-finite points')
    _check_coords('Path', [float(np.abs(pts).max())] if len(pts) else [])
    return pts


def array_to_path(points: np.ndarray, stamp, frame_id: str = 'map') -> Path:
    pts = np.asarray(points, dtype=float)
    pts = pts.reshape(-1, pts.shape[-1] if pts.ndim == 2 else 3)
    msg = Path()
    msg.header = make_header(stamp, frame_id)
    for i, p in enumerate(pts):
        ps = PoseStamped()
        ps.header = msg.header
        ps.pose.position.x, ps.pose.position.y = float(p[0]), float(p[1])
        ps.pose.position.z = float(p[2]) if len(p) > 2 else 0.0
        # Orientation along the path, so RViz/Foxglove draw it sensibly.
        j = min(i + 1, len(pts) - 1)
        k = max(j - 1, 0)
        yaw = math.atan2(pts[j][1] - pts[k][1], pts[j][0] - pts[k][0]) if j != k else 0.0
        ps.pose.orientation.w, ps.pose.orientation.z = math.cos(yaw / 2), math.sin(yaw / 2)
        msg.poses.append(ps)
    return msg


# --------------------------------------------------------------------------- maps


def map_to_cloud(gmap: GaussianMap, stamp, frame_id: str = 'map') -> PointCloud2:
    body = encode_cloud(gmap)
    msg = PointCloud2()
    msg.header = make_header(stamp, frame_id)
    msg.height, msg.width = 1, int(body.width)
    msg.fields = [PointField(name=f.name, offset=int(f.offset), datatype=int(f.datatype),
                             count=int(f.count)) for f in body.fields]
    msg.is_bigendian = bool(body.is_bigendian)
    msg.point_step = int(body.point_step)
    msg.row_step = int(body.point_step * body.width)
    msg.data = body.data
    msg.is_dense = True
    return msg


def cloud_to_map(msg: PointCloud2) -> GaussianMap:
    """PointCloud2 -> GaussianMap; ValueError on a cloud that is not a valid Gaussian map."""
    fields = [CloudField(f.name, int(f.offset), int(f.datatype), int(f.count))
              for f in msg.fields]
    gmap = decode_cloud(fields, int(msg.point_step), int(msg.width), int(msg.height),
                        msg.data, bool(msg.is_bigendian))
    if len(gmap) and not np.all(np.isfinite(gmap.means)):
        raise ValueError('map has non-finite Gaussian means')
    return gmap


# --------------------------------------------------------------------------- barrier state

BARRIER_STATE_NAMES = (
    'h_s',                      # the certified lower bound of the composite barrier
    'h_s_softmin',              # the soft-min value itself (before any culling bound)
    'bound_low', 'bound_high',  # interval that contains the exact soft-min over all Gaussians
    'min_rho',
    'grad_x', 'grad_y', 'grad_z',
    'hess_xx', 'hess_xy', 'hess_xz', 'hess_yy', 'hess_yz', 'hess_zz',
    'perception_active',        # 1.0 when h_p and its gradient are valid, else 0.0
    'h_p', 'grad_p_x', 'grad_p_y', 'grad_p_z', 'grad_p_yaw',
    'eval_x', 'eval_y', 'eval_z', 'eval_yaw', 'eval_v',  # state it was evaluated at
    'beta', 'evaluated', 'total',                       # Gaussians evaluated / in the map
    'eval_ms',                  # evaluation time in the barrier node
    'body_offset',              # [m] the body point ahead of eval_x/y (along eval_yaw) it is for
    # the soft-min's Hessian without its switching term (BarrierValue.hessian_mean; the
    # controller's retry of a row infeasible at a ridge, QpParams.mean_hessian_retry_h)
    'hess_mean_xx', 'hess_mean_xy', 'hess_mean_xz', 'hess_mean_yy', 'hess_mean_yz',
    'hess_mean_zz',
)
# States recorded before body_offset was added decode with body_offset 0 (the base point),
# and before the mean Hessian was with none (hessian_mean None: no retry).
BARRIER_STATE_NAMES_BEFORE_MEAN_HESSIAN = BARRIER_STATE_NAMES[:-6]
BARRIER_STATE_NAMES_BEFORE_BODY = BARRIER_STATE_NAMES_BEFORE_MEAN_HESSIAN[:-1]
_IDX = {n: i for i, n in enumerate(BARRIER_STATE_NAMES)}


@dataclass
class BarrierState:
    stamp: float
    frame_id: str
    h_s: float
    h_s_softmin: float
    bound_low: float
    bound_high: float
    min_rho: float
    grad: np.ndarray       # (3,)
    hessian: np.ndarray    # (3, 3) symmetric
    perception_active: bool
    h_p: float
    grad_p: np.ndarray     # (4,) x, y, z, yaw
    eval_state: np.ndarray  # (5,) x, y, z, yaw, v
    beta: float
    evaluated: int
    total: int
    eval_ms: float = 0.0
    body_offset: float = 0.0   # [m] evaluated at the body point this far ahead (the car's)
    hessian_mean: Optional[np.ndarray] = None   # (3, 3), None: not sent (encoded as hessian)

    def eval_position(self) -> np.ndarray:
        """Where the barrier was evaluated: the body point ``body_offset`` ahead of the
        evaluated state's position along its yaw."""
        from ..control.body import body_point
        e = self.eval_state
        return body_point((e[0], e[1], e[3]), self.body_offset, e[2])

    def corrected(self, position: np.ndarray) -> Tuple[float, np.ndarray, np.ndarray]:
        """First-order (plus Hessian) correction of (h, grad, hess) to a nearby position
        (of the same body point: :meth:`eval_position` is where it was evaluated).

        The point moved from there since the barrier was evaluated;
        h(p) ~= h + g.dp + 1/2 dp.H.dp and grad(p) ~= g + H dp.
        """
        dp = np.asarray(position, dtype=float)[:3] - self.eval_position()
        h = self.h_s + float(self.grad @ dp) + 0.5 * float(dp @ self.hessian @ dp)
        return h, self.grad + self.hessian @ dp, self.hessian


def _sym6(H) -> tuple:
    return H[0, 0], H[0, 1], H[0, 2], H[1, 1], H[1, 2], H[2, 2]


def _from_sym6(h) -> np.ndarray:
    return np.array([[h[0], h[1], h[2]], [h[1], h[3], h[4]], [h[2], h[4], h[5]]])


def barrier_state_to_msg(s: BarrierState) -> JointState:
    vals = np.zeros(len(BARRIER_STATE_NAMES))
    H = np.asarray(s.hessian, dtype=float)
    for k, v in (('h_s', s.h_s), ('h_s_softmin', s.h_s_softmin), ('bound_low', s.bound_low),
                 ('bound_high', s.bound_high), ('min_rho', s.min_rho),
                 ('perception_active', 1.0 if s.perception_active else 0.0),
                 ('h_p', s.h_p if s.perception_active else 0.0), ('beta', s.beta),
                 ('evaluated', s.evaluated), ('total', s.total), ('eval_ms', s.eval_ms),
                 ('body_offset', s.body_offset)):
        vals[_IDX[k]] = v
    vals[_IDX['grad_x']:_IDX['grad_z'] + 1] = s.grad
    vals[_IDX['hess_xx']:_IDX['hess_zz'] + 1] = _sym6(H)
    vals[_IDX['hess_mean_xx']:_IDX['hess_mean_zz'] + 1] = _sym6(
        H if s.hessian_mean is None else np.asarray(s.hessian_mean, dtype=float))
    gp = s.grad_p if s.perception_active else np.zeros(4)
    vals[_IDX['grad_p_x']:_IDX['grad_p_yaw'] + 1] = gp
    vals[_IDX['eval_x']:_IDX['eval_v'] + 1] = s.eval_state
    if not np.all(np.isfinite(vals)):
        raise ValueError('barrier state has non-finite values; not publishing it')
    msg = JointState()
    msg.header = make_header(s.stamp, s.frame_id)
    msg.name = list(BARRIER_STATE_NAMES)
    msg.position = [float(v) for v in vals]
    return msg


def msg_to_barrier_state(msg: JointState) -> BarrierState:
    """Validate and decode; ValueError names what is wrong (names, sizes, finiteness)."""
    names = list(msg.name)
    legacy = names == list(BARRIER_STATE_NAMES_BEFORE_BODY)
    no_mean = legacy or names == list(BARRIER_STATE_NAMES_BEFORE_MEAN_HESSIAN)
    if names != list(BARRIER_STATE_NAMES) and not no_mean:
        missing = [n for n in BARRIER_STATE_NAMES if n not in names]
        raise ValueError('barrier state names do not match the encoding'
                         + (f' (missing {missing[:4]})' if missing else ' (order differs)'))
    v = np.asarray(msg.position, dtype=float)
    if v.shape != (len(names),):
        raise ValueError(f'barrier state has {v.size} values for {len(names)} names')
    if not np.all(np.isfinite(v)):
        bad = [n for n, x in zip(names, v) if not math.isfinite(x)]
        raise ValueError(f'barrier state has non-finite values: {bad[:4]}')
    if len(msg.velocity) or len(msg.effort):
        raise ValueError('barrier state must leave velocity and effort empty')
    if v[_IDX['bound_low']] > v[_IDX['bound_high']] + 1e-9:
        raise ValueError('barrier state interval is empty (bound_low > bound_high)')
    if v[_IDX['beta']] <= 0:
        raise ValueError('barrier state beta must be positive')
    H = _from_sym6(v[_IDX['hess_xx']:_IDX['hess_zz'] + 1])
    return BarrierState(
        stamp=stamp_to_sec(msg.header.stamp), frame_id=msg.header.frame_id,
        h_s=v[_IDX['h_s']], h_s_softmin=v[_IDX['h_s_softmin']],
        bound_low=v[_IDX['bound_low']], bound_high=v[_IDX['bound_high']],
        min_rho=v[_IDX['min_rho']], grad=v[_IDX['grad_x']:_IDX['grad_z'] + 1].copy(),
        hessian=H, perception_active=v[_IDX['perception_active']] > 0.5,
        h_p=v[_IDX['h_p']], grad_p=v[_IDX['grad_p_x']:_IDX['grad_p_yaw'] + 1].copy(),
        eval_state=v[_IDX['eval_x']:_IDX['eval_v'] + 1].copy(), beta=v[_IDX['beta']],
        evaluated=int(v[_IDX['evaluated']]), total=int(v[_IDX['total']]),
        eval_ms=v[_IDX['eval_ms']], body_offset=0.0 if legacy else float(v[_IDX['body_offset']]),
        hessian_mean=None if no_mean else _from_sym6(
            v[_IDX['hess_mean_xx']:_IDX['hess_mean_zz'] + 1]))


# --------------------------------------------------------------------------- commands


def make_ackermann(steering_angle: float, speed: float, acceleration: float = 0.0,
                   jerk: float = 0.0, steering_angle_velocity: float = 0.0, stamp=None,
                   frame_id: str = 'base_link'):
    from ackermann_msgs.msg import AckermannDriveStamped
    vals = (steering_angle, speed, acceleration, jerk, steering_angle_velocity)
    if not all(math.isfinite(v) for v in vals):
        raise ValueError('Ackermann command has non-finite fields')
    msg = AckermannDriveStamped()
    msg.header = make_header(stamp if stamp is not None else Time(), frame_id)
    d = msg.drive
    d.steering_angle, d.speed, d.acceleration = float(steering_angle), float(speed), \
        float(acceleration)
    d.jerk, d.steering_angle_velocity = float(jerk), float(steering_angle_velocity)
    return msg


def make_twist(linear_x: float, angular_z: float, stamp=None,
               frame_id: str = 'base_link') -> TwistStamped:
    """TwistStamped as ros2_controllers' ackermann steering controller takes it as reference."""
    if not (math.isfinite(linear_x) and math.isfinite(angular_z)):
        raise ValueError('Twist command has non-finite fields')
    msg = TwistStamped()
    msg.header = make_header(stamp if stamp is not None else Time(), frame_id)
    msg.twist.linear.x = float(linear_x)
    msg.twist.angular.z = float(angular_z)
    return msg
