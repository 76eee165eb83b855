"""Trajectory-relevant information utility and the perception barrier (eq. 12-13).

For a robot pose (x, y, z, yaw) and a nominal path:

1. the masked set G_Omega (:mod:`.mask`) of obstacle Gaussians near the path;
2. the Fisher information H_i(pose) (3x3 block of each masked mean) that an
   RGB-D view from the camera on the robot would carry, by one of two models
   (``PerceptionParams.model``): ``'footprint'`` (default), the closed-form
   per-Gaussian integral of the renderer's per-pixel terms with a scattered
   occlusion buffer (:mod:`semsafe_ros.render.footprint`; docs/perception.md
   measures its agreement: I within ~10 % on the plant, rank correlation of I
   across poses 0.93-0.99, the same I_c), or ``'exact'``, the renderer's
   information model (:func:`semsafe_ros.render.information.position_information`)
   rendered at low resolution from only the Gaussians whose pixel footprint
   meets a masked one's (its occluders and what lies behind it), which gives
   the same H as rendering the whole map (:meth:`PerceptionUtility.view_set`);
3. I(pose) = c * tr(H(pose) H_prior^-1) over the masked set
   (:func:`semsafe_ros.render.information.information_utility`), with
   H_prior_i = H_acc_i + lambda I: H_acc_i is ``GaussianMap.info``, the
   information the mapper accumulates (and :meth:`PerceptionUtility.observe`
   adds after an executed view, through the same function), lambda the same
   regulariser as ``PositionUncertainty.reg``;
4. h_p = I - I_c and its gradient w.r.t. (x, y, z, yaw): ``gradient='auto'``
   takes the model's own: autograd through the closed form for 'footprint' (it
   has no pixel ripple), central differences over a few rendered pixels for
   'exact' (below); 'fd' / 'autograd' force one.

Why the exact model's default is the smoothed gradient: I is a sum over pixels of sampled
splat footprints, so at 80x60 it carries a ripple with a period of one pixel
(about 0.015 rad of yaw). The pointwise derivative of that ripple is much
larger than the trend a controller should follow: on a 3 m wall of 1200
Gaussians 2 m ahead at 80x60, the autograd yaw derivative varies by +-60000
between poses 0.01 rad apart while I itself changes by about 13000 per rad
(docs/perception.md). Central differences over +-3 pixels follow the secant
slope of I to within about 20% there.

Normalisation (what makes I_c mean the same across scenes, map sizes and
render resolutions): ``c = (info pixels / rendered pixels) / (3 |G_Omega|)``.

- The pixel ratio puts the predicted H on the scale of H_acc: the mapper
  accumulates the information of each fused frame rendered at
  ``info_resolution`` (``FusionParams.info_width x info_height``, 80x60), and
  pixel noise is independent, so information sums over pixels; rendering at
  another resolution is rescaled to that one.
- tr(H_i H_prior_i^-1) is dimensionless: the relative information increment of
  Gaussian i summed over its three position directions (for one direction the
  variance shrinks by the factor 1 / (1 + H / H_prior)). Dividing by
  3 |G_Omega| gives the mean relative increment per position coordinate of a
  path-relevant Gaussian: I = 0.1 means "this view would add, on average, 10%
  to the information of every coordinate of the Gaussians the path depends
  on". Masked Gaussians the view cannot see count with zero, so a view of half
  the mask scores half.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional, Tuple

import numpy as np

from ..map import PositionUncertainty
from ..map.gaussians import regularised_inverse
from .mask import MaskParams, TrajectoryMask, as_path, straight_path
from .pose import CameraMount, as_pose, camera_to_world, camera_to_world_torch


@dataclass
class PerceptionParams:
    mask: MaskParams = field(default_factory=MaskParams)
    info_threshold: float = 0.2      # I_c, in the normalised units above (docs/perception.md)
    reg: float = PositionUncertainty().reg  # lambda: H_prior = H_acc + lambda I (one prior for map and perception)
    resolution: Tuple[int, int] = (80, 60)       # rendered width x height
    info_resolution: Tuple[int, int] = (80, 60)  # the mapper's H_i render size (FusionParams)
    opacity_min: float = 0.1         # masked set: the obstacles the barrier counts
    render_opacity_min: float = 1.0 / 255.0  # fainter Gaussians are not rendered (renderer's cull)
    near: float = 0.05               # [m] near plane
    far: float = 50.0                # [m] far plane
    path_length: float = 2.0         # [m] default nominal path: straight ahead along yaw
    model: str = 'footprint'         # 'footprint' (closed form, render.footprint) or 'exact'
                                     # (the pair renderer, render.information)
    gradient: str = 'auto'           # 'fd' (smoothed central differences), 'autograd', or
                                     # 'auto': the model's default (footprint: autograd, exact: fd)
    fd_pixels: float = 3.0           # central-difference step, in rendered pixels: yaw step
                                     # fd_pixels / fx, position step that times the median depth
    dtype: str = 'float32'           # render precision (float64 for derivative checks)
    footprint: Optional[object] = None  # model='footprint' settings (None: defaults)

    def __post_init__(self):
        for name in ('resolution', 'info_resolution'):
            w, h = getattr(self, name)
            if int(w) != w or int(h) != h or w < 1 or h < 1:
                raise ValueError(f'{name} must be positive integers, got {getattr(self, name)}')
        if not (self.reg > 0 and 0 < self.near < self.far
                and self.path_length >= 0 and np.isfinite(self.info_threshold)
                and self.fd_pixels > 0):
            raise ValueError(f'invalid PerceptionParams {self}')
        if self.model not in ('footprint', 'exact'):
            raise ValueError(f"model must be 'footprint' or 'exact', got {self.model!r}")
        if self.gradient not in ('auto', 'autograd', 'fd'):
            raise ValueError(f"gradient must be 'auto', 'autograd' or 'fd', got {self.gradient!r}")
        if self.dtype not in ('float32', 'float64'):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")

    @property
    def gradient_mode(self) -> str:
        """'fd' or 'autograd': ``gradient`` with 'auto' resolved for the model."""
        if self.gradient != 'auto':
            return self.gradient
        return 'autograd' if self.model == 'footprint' else 'fd'


@dataclass
class PerceptionValue:
    """I, h_p = I - I_c and d h_p / d(x, y, z, yaw): the perception row's inputs."""

    info: float
    h_p: float
    grad_pose: np.ndarray    # (4,) d h_p / d(x, y, z, yaw) (= dI/dpose); zeros when not computed
    masked: int              # |G_Omega|
    visible: int             # masked Gaussians whose footprint can reach the image
    rendered: int            # Gaussians rendered (visible masked + all sharing their pixels)
    time_ms: float

    def row(self):
        """(h_p, grad_pose): what the CBF-QP's perception row takes (``CbfQp.step(perception=)``)."""
        return self.h_p, self.grad_pose

    @property
    def empty(self) -> bool:
        """No information in this evaluation: no masked Gaussian, or I = 0 with an all-zero
        pose gradient (nothing of the mask in view). Its row, h_p = -I_c with a zero
        gradient, only the slack can meet: it never changes u."""
        return self.masked == 0 or (self.info == 0.0 and not np.any(self.grad_pose))

    def as_dict(self) -> dict:
        return {'info': self.info, 'h_p': self.h_p,
                'grad_pose': [float(g) for g in self.grad_pose], 'masked': self.masked,
                'visible': self.visible, 'rendered': self.rendered, 'time_ms': self.time_ms}


def default_camera():
    """The sensor: PrimeSense intrinsics (fx = fy = 525 at 640x480, as data/icl_livingroom1)."""
    from semsafe_ros.render.camera import PinholeCamera
    return PinholeCamera.primesense(640, 480)


def prior_information(info: Optional[np.ndarray], ids: np.ndarray, reg: float) -> np.ndarray:
    """(M, 3, 3) H_prior = H_acc + reg I of the Gaussians ``ids`` (reg I alone without info)."""
    ids = np.asarray(ids, dtype=np.int64)
    if info is None:
        return np.broadcast_to(reg * np.eye(3), (len(ids), 3, 3)).copy()
    A = info[ids] + reg * np.eye(3)
    return 0.5 * (A + np.swapaxes(A, 1, 2))


class PerceptionUtility:
    """The perception barrier of one map, reused across poses and paths.

    ``camera``: the sensor intrinsics (any resolution: the render uses
    ``camera.scaled(*params.resolution)``, the same field of view);
    ``mount``: camera-to-base extrinsic; ``noise``: the renderer's
    :class:`SensorNoise` (its default, the mapper's default, when None);
    ``min_rho_fn``: P (K, 3) -> (K,) certified min rho for the mask radii,
    normally ``SafetyBarrier(gmap, ...).min_rho``.

    The map is read, not copied: information the mapper (or :meth:`observe`)
    adds to ``gmap.info`` is seen by the next evaluation. A map whose arrays
    are replaced (a grown map) needs a new PerceptionUtility.
    """

    def __init__(self, gmap, camera=None, mount: CameraMount = CameraMount(), noise=None,
                 params: PerceptionParams = PerceptionParams(), min_rho_fn=None, device=None):
        import torch
        from semsafe_ros.render.information import SensorNoise
        from semsafe_ros.render.splat import default_device, map_tensors
        if len(gmap) == 0:
            raise ValueError('perception needs a non-empty Gaussian map')
        gmap.validate()
        self.gmap = gmap
        self.camera = default_camera() if camera is None else camera
        self.render_camera = self.camera.scaled(*params.resolution)
        self.mount = mount
        self.noise = SensorNoise() if noise is None else noise
        self.params = params
        self.device = default_device() if device is None else torch.device(device)
        self.dtype = getattr(torch, params.dtype)
        self._tensors = map_tensors(gmap, self.device, self.dtype)  # render inputs, built once
        self._footprint = None
        self._obstacles = np.flatnonzero(gmap.opacity_mask(params.opacity_min))
        self._mask = TrajectoryMask(gmap.means[self._obstacles], params.mask, min_rho_fn)
        self._renderable = np.flatnonzero(gmap.opacity >= params.render_opacity_min)
        # 3.5-sigma extent of each splat (the renderer's own cull radius).
        self._extent = 3.5 * gmap.scales.max(axis=1)
        iw, ih = params.info_resolution
        self.pixel_scale = (iw * ih) / self.render_camera.num_pixels

    # ---- the masked set --------------------------------------------------
    def nominal_path(self, pose) -> np.ndarray:
        """The default path: ``path_length`` straight ahead along yaw, at the pose's height."""
        x, y, z, yaw = as_pose(pose)
        return straight_path([x, y, z], yaw, self.params.path_length, self.params.mask.spacing)

    def masked(self, path) -> np.ndarray:
        """Indices into the map of the masked obstacle Gaussians for ``path``."""
        return self._obstacles[self._mask(as_path(path))]

    # ---- what one view renders --------------------------------------------
    def view_set(self, cam_to_world: np.ndarray, ids: np.ndarray, fd: bool = False):
        """(rendered indices into the map, positions of the visible masked ones among them,
        FD steps (position [m], yaw [rad]) or None).

        H_i of a masked Gaussian is a sum over the pixels of its footprint, and
        the composite at those pixels depends on every Gaussian covering them,
        in front (occluders) and behind (what moving it reveals). So the render
        keeps exactly the Gaussians whose pixel box overlaps the union of the
        masked ones' boxes: the result equals rendering the whole map
        (test_perception_utility checks it), at the cost of the masked part of
        the image only. Dropping what lies behind instead (occluders only)
        changed I by 18-61% in that test. With ``fd`` every box is swept over
        the stepped poses of the central differences (a bound on how far a
        point at its depth moves in the image), so one set serves all of them.
        """
        cam = self.render_camera
        R, t = cam_to_world[:3, :3], cam_to_world[:3, 3]
        cand = self._renderable
        # camera frame R^T (mu - t); einsum, not BLAS: a threaded (N,3)@(3,3) is 10x slower
        # on a shared machine
        pc = np.einsum('ni,ij->nj', self.gmap.means[cand] - t, R)
        z = pc[:, 2]
        front = np.flatnonzero((z > self.params.near) & (z < self.params.far))
        cand, pc, z = cand[front], pc[front], z[front]
        tx, ty = pc[:, 0] / z, pc[:, 1] / z
        u, v = cam.fx * tx + cam.cx, cam.fy * ty + cam.cy
        f = max(cam.fx, cam.fy)
        # Pixel radius bounding the renderer's box: 3.5 sigma projected, stretched off-axis
        # (the EWA Jacobian), plus blur and rounding.
        rad = f * self._extent[cand] / z * np.sqrt(1.0 + tx * tx + ty * ty) + 2.0
        W, H = cam.width, cam.height
        is_masked = np.zeros(len(self.gmap), dtype=bool)
        is_masked[ids] = True
        steps = None
        if fd:
            near_img = ((np.abs(u - cam.cx) <= W + rad) & (np.abs(v - cam.cy) <= H + rad)
                        & is_masked[cand])
            if not near_img.any():
                return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), None
            steps = self.fd_steps(float(np.median(z[near_img])))
            dp, dyaw = steps
            zs = np.maximum(z - dp, self.params.near)
            rad = rad + (f * dp * (1.0 + np.abs(tx) + np.abs(ty)) / zs
                         + f * dyaw * (1.0 + tx * tx + ty * ty) * 1.05 + 1.0)
        onimg = (u + rad >= -0.5) & (u - rad <= W - 0.5) & (v + rad >= -0.5) & (v - rad <= H - 0.5)
        vis = onimg & is_masked[cand]
        if not vis.any():
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), steps
        # Coverage of the masked boxes on the pixel grid (difference array -> 2D
        # cumulative sum), then one summed-area lookup per candidate box.
        def box(uu, vv, rr):
            x0 = np.clip(np.floor(uu - rr), 0, W - 1).astype(np.int64)
            x1 = np.clip(np.ceil(uu + rr), 0, W - 1).astype(np.int64)
            y0 = np.clip(np.floor(vv - rr), 0, H - 1).astype(np.int64)
            y1 = np.clip(np.ceil(vv + rr), 0, H - 1).astype(np.int64)
            return x0, x1, y0, y1
        x0, x1, y0, y1 = box(u[vis], v[vis], rad[vis])
        diff = np.zeros((H + 1, W + 1), dtype=np.int64)
        np.add.at(diff, (y0, x0), 1)
        np.add.at(diff, (y0, x1 + 1), -1)
        np.add.at(diff, (y1 + 1, x0), -1)
        np.add.at(diff, (y1 + 1, x1 + 1), 1)
        covered = (np.cumsum(np.cumsum(diff, 0), 1)[:H, :W] > 0).astype(np.int64)
        sat = np.zeros((H + 1, W + 1), dtype=np.int64)
        sat[1:, 1:] = np.cumsum(np.cumsum(covered, 0), 1)
        cx0, cx1, cy0, cy1 = box(u, v, rad)
        hits = sat[cy1 + 1, cx1 + 1] - sat[cy0, cx1 + 1] - sat[cy1 + 1, cx0] + sat[cy0, cx0]
        rendered = cand[onimg & (hits > 0)]
        return rendered, np.flatnonzero(is_masked[rendered]), steps

    def _subset_tensors(self, rendered: np.ndarray) -> dict:
        import torch
        idx = torch.as_tensor(rendered, dtype=torch.long, device=self.device)
        return {k: v[idx] for k, v in self._tensors.items()}

    # ---- I, h_p, gradient ---------------------------------------------------
    def evaluate(self, pose, path=None, ids=None, gradient: bool = True) -> PerceptionValue:
        """I, h_p and (if ``gradient``) d h_p/d(x, y, z, yaw) at the robot ``pose``.

        ``path``: the nominal path (K, 3); default :meth:`nominal_path`.
        ``ids``: a precomputed masked set (skips the mask), e.g. when several
        poses share one path.
        """
        t0 = time.perf_counter()
        pose = as_pose(pose)
        if ids is None:
            ids = self.masked(self.nominal_path(pose) if path is None else path)
        ids = np.asarray(ids, dtype=np.int64)
        M = len(ids)
        info, grad, visible, rendered = 0.0, np.zeros(4), 0, 0
        if M and self.params.model == 'footprint':
            info, grad, visible, rendered = self._footprint_value(pose, ids, gradient)
        elif M:
            T = camera_to_world(pose, self.mount)
            fd = gradient and self.params.gradient_mode == 'fd'
            rendered_ids, target, steps = self.view_set(T, ids, fd=fd)
            visible, rendered = len(target), len(rendered_ids)
            if visible:
                ts = self._subset_tensors(rendered_ids)
                prior = prior_information(self.gmap.info, rendered_ids[target], self.params.reg)
                scale = self.pixel_scale / (3.0 * M)
                if gradient and not fd:
                    info, grad = self._info_autograd(ts, target, prior, pose, scale)
                else:
                    info = self._info(ts, target, prior, T, scale)
                    if fd:
                        grad = self._grad_fd(ts, target, prior, pose, scale, steps)
        return PerceptionValue(info=float(info), h_p=float(info - self.params.info_threshold),
                               grad_pose=np.asarray(grad, dtype=np.float64), masked=M,
                               visible=visible, rendered=rendered,
                               time_ms=1e3 * (time.perf_counter() - t0))

    # ---- the closed-form model (render.footprint) ------------------------------
    def footprint_model(self):
        """The map's :class:`~semsafe_ros.render.footprint.FootprintModel` (built on first use)."""
        if self._footprint is None:
            from semsafe_ros.render.footprint import FootprintModel
            self._footprint = FootprintModel(self._tensors, self.params.footprint)
        return self._footprint

    def _footprint_value(self, pose, ids, gradient):
        """(I, grad, visible, rendered) with the closed-form blocks: I = c sum_i tr(H_i P_i^-1)."""
        import torch
        fm = self.footprint_model()
        M = len(ids)
        scale = self.pixel_scale / (3.0 * M)
        # P^-1 by its 6 unique entries (00, 01, 02, 11, 12, 22), world frame
        if self.gmap.info is None:   # P = reg I
            w = np.broadcast_to(np.array([1.0, 0, 0, 1.0, 0, 1.0]) / self.params.reg, (M, 6))
        else:
            w = regularised_inverse(self.gmap.info[ids], self.params.reg, unique=True)
        w_np = np.ascontiguousarray(w, dtype=np.float64)
        w = torch.as_tensor(w_np, dtype=self.dtype, device=self.device)
        diag = {}

        def info_at(T):   # tr(H P^-1) summed without forming the blocks
            if fm.compiled and not isinstance(T, torch.Tensor):   # compiled, float64
                val, _, d = fm.utility_grad(T, ids, w_np, self.render_camera, self.noise,
                                            self.params.near, self.params.far,
                                            tangents=np.zeros((0, 4, 4)))
            else:
                val, d = fm.utility(T, ids, w, self.render_camera, self.noise,
                                    self.params.near, self.params.far)
            diag.update(d)
            return scale * val
        grad = np.zeros(4)
        mode = self.params.gradient_mode
        if gradient and mode == 'autograd' and fm.compiled:
            # compiled (CPU): I and its derivative along each pose component in one pass of
            # the kernels, reverse mode by hand, no autograd graph (FootprintModel.utility_grad)
            from .pose import camera_pose_jacobian
            val, g, d = fm.utility_grad(
                camera_to_world(pose, self.mount), ids, w_np, self.render_camera, self.noise,
                self.params.near, self.params.far,
                tangents=np.moveaxis(camera_pose_jacobian(pose, self.mount), 2, 0))
            return scale * val, scale * g, d.get('visible', 0), d.get('rendered', 0)
        if gradient and mode == 'autograd':
            pose_t = torch.tensor(pose, dtype=torch.float64, requires_grad=True)
            val = info_at(camera_to_world_torch(pose_t, self.mount))
            if val.requires_grad:
                (g,) = torch.autograd.grad(val, pose_t, allow_unused=True)
                grad = np.zeros(4) if g is None else g.detach().cpu().numpy()
            info = float(val.detach())
        else:
            with torch.no_grad():
                T = camera_to_world(pose, self.mount)
                info = float(info_at(T))
                vis = dict(diag)
                if gradient and info != 0.0:
                    steps = self.fd_steps(self.median_depth(T, ids))
                    grad = self._central_differences(lambda Ts: float(info_at(Ts)), pose, steps)
                diag = vis
        return info, grad, diag.get('visible', 0), diag.get('rendered', 0)

    def _utility(self, ts, target, prior, cam_to_world, differentiable):
        from semsafe_ros.render.information import information_utility, position_information
        H = position_information(ts, self.render_camera, cam_to_world, self.noise, ids=target,
                                 differentiable=differentiable, near=self.params.near,
                                 far=self.params.far)
        if not differentiable:
            import torch
            H = torch.as_tensor(H, dtype=torch.float64)
        return information_utility(H.double(), prior)

    def _info(self, ts, target, prior, T, scale) -> float:
        return scale * float(self._utility(ts, target, prior, T, False))

    def _info_autograd(self, ts, target, prior, pose, scale):
        import torch
        pose_t = torch.tensor(pose, dtype=torch.float64, requires_grad=True)
        T = camera_to_world_torch(pose_t, self.mount)
        info = scale * self._utility(ts, target, prior, T, True)
        if not info.requires_grad:  # nothing visible produced a pair: flat
            return float(info), np.zeros(4)
        (g,) = torch.autograd.grad(info, pose_t, allow_unused=True)
        g = np.zeros(4) if g is None else g.detach().cpu().numpy()
        return float(info.detach()), g

    def median_depth(self, cam_to_world: np.ndarray, ids: np.ndarray) -> float:
        """Median camera depth of the Gaussians ``ids`` beyond the near plane (1.0 if none)."""
        z = (self.gmap.means[ids] - cam_to_world[:3, 3]) @ cam_to_world[:3, 2]
        z = z[z > self.params.near]
        return float(np.median(z)) if len(z) else 1.0

    def fd_steps(self, depth: float) -> Tuple[float, float]:
        """(position step [m], yaw step [rad]): ``fd_pixels`` rendered pixels at ``depth``."""
        dyaw = self.params.fd_pixels / self.render_camera.fx
        return max(float(depth), self.params.near) * dyaw, dyaw

    def _grad_fd(self, ts, target, prior, pose, scale, steps) -> np.ndarray:
        """Central differences, all stepped views rendered from the one swept set."""
        return self._central_differences(lambda T: self._info(ts, target, prior, T, scale),
                                         pose, steps)

    def _central_differences(self, info_fn, pose, steps) -> np.ndarray:
        """(4,) central differences of ``info_fn(cam_to_world)`` w.r.t. (x, y, z, yaw)."""
        dp, dyaw = steps
        g = np.zeros(4)
        for k, h in enumerate((dp, dp, dp, dyaw)):
            e = np.zeros(4)
            e[k] = h
            hi = info_fn(camera_to_world(pose + e, self.mount))
            lo = info_fn(camera_to_world(pose - e, self.mount))
            g[k] = (hi - lo) / (2 * h)
        return g

    # ---- H_prior update after an executed view ------------------------------
    def view_information(self, pose) -> np.ndarray:
        """(N, 3, 3) information one view at ``pose`` adds to every Gaussian of the map.

        The same call the mapper makes for each fused frame
        (``position_information`` of the whole map at ``info_resolution``), so
        H_acc has one definition."""
        from semsafe_ros.render.information import position_information
        T = camera_to_world(as_pose(pose), self.mount)
        cam = self.camera.scaled(*self.params.info_resolution)
        return np.asarray(position_information(self._tensors, cam, T, self.noise,
                                               near=self.params.near, far=self.params.far),
                          dtype=np.float64)

    def observe(self, pose) -> int:
        """H_prior += H(pose): add one executed view's information to ``gmap.info``.

        The in-process stand-in for the mapper fusing a real frame at that pose
        (simulator, tests); returns how many Gaussians gained information.
        """
        H = self.view_information(pose)
        if self.gmap.info is None:
            self.gmap.info = np.zeros((len(self.gmap), 3, 3))
        self.gmap.info += H
        self.gmap.invalidate()
        return int((np.abs(H).reshape(len(H), -1).max(axis=1) > 0).sum())


def compile_kernels(threads=(1,), gaussians: int = 400, seed: int = 0) -> float:
    """Compile the footprint model's numba kernels, or load them from numba's cache, by one
    I + gradient and one value-only evaluation of a small random map per torch thread count
    in ``threads`` (more than one thread uses the parallel variants). Returns the seconds it
    took. The first evaluation of a process without the cache otherwise compiles them with
    the GIL held (~20 s per thread count on a loaded 2-core machine), stalling a node's
    other callbacks.
    """
    import torch

    from semsafe_ros.map.gaussians import GaussianMap
    rng = np.random.default_rng(seed)
    n = int(gaussians)
    q = rng.normal(size=(n, 4))
    gmap = GaussianMap(means=np.column_stack([rng.uniform(1.0, 3.0, n),
                                              rng.uniform(-1.0, 1.0, n),
                                              rng.uniform(0.0, 0.6, n)]),
                       quats=q / np.linalg.norm(q, axis=1, keepdims=True),
                       log_scales=np.full((n, 3), np.log(0.03)),
                       opacity_logits=np.full(n, 2.0), f_dc=np.zeros((n, 3)))
    t0 = time.perf_counter()
    before = torch.get_num_threads()
    try:
        for k in threads:
            torch.set_num_threads(max(1, int(k)))
            util = PerceptionUtility(gmap)  # a new one: a reused view would skip the kernels
            util.evaluate((0.0, 0.0, 0.0, 0.0), gradient=True)
            util.evaluate((0.0, 0.0, 0.0, 0.0), gradient=False)
    finally:
        torch.set_num_threads(before)
    return time.perf_counter() - t0
