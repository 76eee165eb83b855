"""`active-perception` (paper Fig. 2, section IV): ours against CAAP-style and safety-only.

A unicycle crosses a procedural scene it knows only in part, mapping it online
from the simulator's rendered RGB-D frames, with three methods that share
everything but the perception row: start and goal, limits and dynamics, the
composite safety barrier, the CBF-QP (piqp), the mapper and the A* replanner.
``dynamics='ackermann'`` runs the same loop with the car (the `ackermann`
experiment does, for the paper's Fig. 4-5).

What the robot knows (:func:`partial_prior`): a sparse prior of the scene,
``prior_fraction`` of the ground-truth splat's Gaussians (floor removed) with
no accumulated information, i.e. ``Sigma_pos = prior_std^2 I`` (the barrier's
and the perception utility's regulariser is ``reg = 1 / prior_std^2``); a
fraction ``unknown_fraction`` of the non-wall objects is absent from it. Each
``camera_every``-th step the world renders a frame that the mapper library
(:class:`~semsafe_ros.mapping.fusion.GaussianFusion`, in process) fuses on top
of the prior: new surfaces become Gaussians, Gaussians seen through are pruned
and every Gaussian in view accumulates its position information ``H_i``, which
shrinks its ``Sigma_pos``. The barrier (``bound_low`` of the certified soft-
min, AV@R clearance with ``Sigma_geo + Sigma_pos``), the occupancy grid of
the planner and the perception inputs are rebuilt from each new map; the
planner replans when its path becomes blocked or the robot leaves it, and takes a path
``replan_shorter`` m shorter when the map opens one.

This is the mechanism that lets perception buy speed: an unobserved prior
Gaussian's clearance is ``c_eps prior_std`` smaller than an observed one's,
so near unobserved obstacles h_s is small and the unicycle's safety row
``(grad h_s . e) v >= -gamma h_s`` caps the speed; observing the Gaussians
the path passes removes that cap. Whether the cap exists depends on how much one
view informs a Gaussian: with independent pixels (``info_noise_scale = 1``) one
view leaves mm-level std, the first view removes the prior's uncertainty before
the robot gets near and the safety-only robot is never slowed by it; the default
``info_noise_scale = 10`` (pixels correlated in ~10x10 blocks, cm-level std after
one view) is where it is (docs/RESULTS.md has both). With ``risk_inflation``
(default) the A* grid inflates every obstacle Gaussian by robot_radius +
``inflation_margin`` + its AV@R uncertainty term ``c_eps sqrt(lambda_max(Sigma_pos))``
(:func:`~semsafe_ros.control.risk_grid.uncertainty_clearance`, rounded up to 0.1 m
classes, at most 0.5 m; the grid's stamp is replaced after each fused frame; with
``risk_check`` its band is checked against the barrier), and when that grid has no path
the planner falls back to the plain inflation (``GridParams.risk_fallback``).
Without it (``--set risk_inflation=false``, the runs before this setting) the path
near uncertain obstacles can lead to h_s = 0, where pure pursuit and the barrier
stand off until the 20 s stall rule ends the run; ``trigger_sigma`` gates the
perception row of both perception methods on uncertainty near the path ahead
(off by default).

Methods (``perception_every``: the perception row is evaluated every k-th
step, the same for both perception methods; ours holds its row in between,
CAAP holds n and sends ``CaapValue.row_at(pose)``, h_p at the current heading):

- ``ours``: :class:`~semsafe_ros.perception.utility.PerceptionUtility` on the
  current map with the trajectory mask on the current A* path (the next
  ``horizon`` metres), ``h_p = I - I_c`` and its yaw derivative (the pose gradient in
  full with ``ours_position_gradient``), the row held back in steps where the safety row
  already binds (``ours_yield_to_safety``, :func:`step_with_row`);
- ``caap``: :class:`~semsafe_ros.perception.caap.CaapField` on the same map,
  ``h_p = <heading, n> - cos 45 deg`` with ``n`` the ascent direction of the
  expected-information field;
- ``safety-only``: no perception row.
- ``known-map`` (reference, not a competitor): safety-only on the whole ground-truth splat
  known from the start to ``known_std`` (1 cm) and not mapped on (fusing frames would add
  Gaussians with a view's uncertainty to a map that has none), the same controller. It
  bounds what any perception method can buy: information can at best take safety-only to
  the time of the robot that needs none, so ``known-map / safety-only`` is the lowest goal
  time ratio an active-perception method can reach in that scene and setting.

Ground truth (collisions, clearance) comes from the scene's meshes,
independent of the map. Reported per scene kind (median over seeds): goal
time, path length, mean speed, mean h_s, mean h_p; a trajectory figure marks
the steps where the perception row is binding (yellow) or relaxed by the
slack (red), and a goal-time figure sets each scene's methods against
safety-only's time and the known-map bound.
"""
from __future__ import annotations

import argparse
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import List, Optional, Sequence

import numpy as np

from .common import Output, markdown_table, pyplot

NAME = 'active-perception'
METHODS = ('ours', 'caap', 'safety-only')     # the compared methods
KNOWN_MAP = 'known-map'                       # the reference: the map known from the start
ALL_METHODS = METHODS + (KNOWN_MAP,)
PERCEIVING = ('ours', 'caap')
GROUND_DYNAMICS = ('unicycle', 'ackermann')
OBSTACLE_Z = (0.05, 2.0)     # [m] height band of the barrier's and the grid's obstacles


@dataclass
class Settings:
    kinds: Sequence[str] = ('room', 'corridor', 'office', 'hall')
    seeds: int = 5                   # scenes per kind: seed .. seed + seeds - 1
    methods: Sequence[str] = ALL_METHODS
    # The robot: 'unicycle' (the paper's Fig. 2) or 'ackermann' (the control core's kinematic
    # bicycle with the HOCBF safety row, its inputs sent through the AckermannDrive encoding
    # of the controller node and the simulator's steering servo; the `ackermann` experiment).
    dynamics: str = 'unicycle'
    actuator_delay: float = 0.0      # [s] command-to-actuation delay of the simulated robot
    steps: int = 1200                # time limit steps * dt
    dt: float = 0.1
    v_des: float = 0.5               # pure-pursuit cruise speed = the unicycle's v_max
                                     # (the car keeps its own v_max, 1 m/s)
    lookahead: float = 0.6
    robot_radius: float = 0.2
    height: float = 0.25             # robot centre height (barrier evaluated there)
    epsilon: float = 0.1             # c = 0.90
    margin: float = 0.1              # soft-min conservatism log(M)/beta
    goal_tolerance: float = 0.3
    # [m] A* grid: obstacles inflated by robot_radius + this. 0.2 (was 0.1): the plain
    # inflation (the risk grid's fallback) must keep the path where h_s > 0. The barrier's
    # zero level lies 0.24 m from an observed wall face (robot centre), 0.26 m at 2.5 cm and
    # 0.31 m at 5 cm residual std (scripts/ap_barrier_zero.py), and the 0.1 m grid lets a
    # path come ~0.07 m (half a cell diagonal) closer than the inflation radius: with 0.1 the
    # fallback path ran at 0.23-0.3 m, inside h_s <= 0, and pure pursuit drove into a
    # stand-off (room 4 for every method, room 3 for ours: v -> 0 with h_s -> 0).
    inflation_margin: float = 0.2
    # A* grid inflation also by each obstacle Gaussian's AV@R uncertainty clearance
    # c_eps sqrt(lambda_max(Sigma_pos)) (GridParams.risk_inflation, 0.1 m classes up to
    # 0.5 m), so the path keeps off where the barrier's h_s is 0 near uncertain obstacles.
    risk_inflation: bool = True
    # The std the risk inflation takes of each Gaussian: 'max', sqrt(lambda_max(Sigma_pos)), or
    # 'normal', the std along its surface normal (sqrt(n^T Sigma_pos n); 'max' where it has no
    # normal). Views of a surface inform its points along the normal only (a point can slide
    # in a featureless plane, the aperture problem), so under 'max' an observed wall keeps the
    # prior's in-plane std and its risk inflation never shrinks (scripts/ap_doorway_views.py);
    # the barrier, directional, is not held by it.
    risk_std: str = 'max'
    # With risk_inflation: the cells that only the risk radii block are checked against the
    # barrier itself after each fused frame ('barrier': a cell where min_i rho_i at the
    # robot's height is >= risk_check_margin is let through, i.e. the direction-free radius
    # is replaced there by the barrier's directional AV@R clearance; RiskGrid); 'none': the
    # radii alone (the runs before this setting). Default 'barrier' since the run of
    # 2026-12-22 (docs/simulator.md, "The hall"): against 'none', 59 of the 60 compared runs
    # reach the goal (56), the offices' median for safety-only is 27.9 s (32.9), and no
    # trial is more than 0.4 s slower but safety-only's corridor 3 (25.6 -> 35.0 s, a
    # stand-off).
    risk_check: str = 'barrier'
    risk_check_margin: float = 0.2  # [m] = the plain inflation's margin
    # [m] the planner also replans when the map changed and a path this much shorter than
    # the rest of the current one has opened (ReplanningPlanner.shorter_by; 0: off, the
    # runs before this setting): a doorway that observation shows wide enough is taken.
    replan_shorter: float = 1.0
    stall_time: float = 20.0         # [s] a run that moves < 0.1 m in this long has stopped
    # The car: back up with the opposite lock once the safety row has held it at rest against
    # what it faces for this long (control.recovery.BackUpRecovery; 0: never, the runs before
    # this setting, where room 0 was a stand-off at its start for every method).
    backup_hold: float = 2.0
    # What is known at the start.
    prior_fraction: float = 0.2      # of the ground-truth splat's Gaussians (floor removed)
    prior_std: float = 0.25          # [m] position std of a Gaussian no view has informed
    unknown_fraction: float = 0.5    # of the non-wall objects, absent from the prior
    # Sensing and mapping.
    camera_every: int = 3            # a frame every k-th step
    width: int = 160                 # camera image (fx = 131.25: 62 deg horizontal FOV)
    height_px: int = 120
    voxel_size: float = 0.05
    # [m] FusionParams.tangent_position_std of the mapper: a fused Gaussian's in-plane std is
    # at most this (its mean is the centroid of the points binned into its voxel; 0.015 =
    # 0.29 x the 5 cm voxel, the std of a filled voxel's points). 0: the views' Fisher
    # information alone, which informs a surface along its normal only and left every fused
    # wall Gaussian at the prior's 0.25 m in-plane (the runs before 2026-12-22). With it and
    # risk_check every method reaches all 20 goals at the known map's median times
    # (docs/simulator.md, "The hall").
    tangent_position_std: float = 0.015
    max_range: float = 4.0
    # What the simulated camera renders (sim WorldConfig.camera_model): 'mesh', the raycast
    # scene meshes (exact depth), or 'splat', the ground-truth splat through the project's
    # renderer (median depth; ~0.2 s a 160x120 frame on 2 cores against ~10 ms,
    # docs/simulator.md).
    camera_model: str = 'mesh'
    hfov_deg: float = 0.0            # horizontal FOV [deg]; 0: fx = 131.25 px at 160 px (62.7 deg)
    # [deg] camera pitch, down positive (sim CameraMount.pitch; the perception utility's mount
    # is the simulator's, CAAP's field is planar and ignores it). 0: level, its 24.6 deg
    # vertical half-FOV misses obstacles below ~0.9 m from the 0.55 m high camera.
    camera_pitch_deg: float = 0.0
    # Pixel noise of the information model (the mapper's H_i and the perception utility's
    # predicted H alike) is SensorNoise() with every sigma times this: k treats a view's
    # pixels as correlated in blocks of about k x k (one view carries 1/k^2 the information
    # of independent pixels). 1: the renderer's independent-pixel default.
    # 10 (default): a single view leaves a Gaussian a position std of ~1-10 cm instead of
    # ~1-10 mm; at 1 the first view removes all prior uncertainty and uncertainty never
    # limits the safety-only robot (docs/RESULTS.md), so the comparison tests nothing.
    # Physically (docs/simulator.md, "The information-noise regime"): SensorNoise's per-pixel
    # sigma_z (1.5 / 2.8 / 4.5 cm at 2 / 3 / 4 m) is that of a low-cost structured-light or
    # active-stereo sensor at that range, but its pixels are not independent: the depth of
    # each comes from a 7x7-9x9 matching window (k ~ 7-9 from that alone), and a view's
    # calibration bias, disparity quantisation and camera pose error are shared by all the
    # pixels of a footprint. Consecutive frames (0.3 s apart, nearly the same viewpoint)
    # also share most of that error, which H_i accumulation treats as independent: with ~10
    # correlated frames k ~ 10 sqrt(10) ~ 30. One view then leaves a Gaussian at 2 / 3 / 4 m
    # a std of 8 / 17 / 23 cm at k = 10, 18 / 24 / 25 cm at k = 30, 24 / 25 / 25 cm (the
    # prior's 25) at k = 100 (1 m: 3, 8, 18 cm; scripts/ap_one_view_std.py). Swept: 10, 30,
    # 100 (docs/simulator.md): no k gave ours a gain; 10 stays the default.
    info_noise_scale: float = 10.0
    # Perception.
    perception_every: int = 3        # perception row evaluated every k-th step, held between
    horizon: float = 3.0             # [m] of the A* path ahead in the trajectory mask
    # I_c (ours). 0.05 (was 0.2), the barrier node's perception.info_threshold, since
    # tangent_position_std: with in-plane uncertainty bounded, a view promises less I over
    # the mask and at 0.2 ours' median mean h_p was -0.14 (0.016 at 0.05, goal times equal).
    info_threshold: float = 0.05
    perception_model: str = 'auto'   # PerceptionParams.model: 'auto' = 'footprint' if present
    gradient: str = 'auto'           # PerceptionParams.gradient ('auto': the model's default)
    # CAAP: d h_p / d(x, y) through n too (True), or n as the step's given reference
    # direction (False: d h_p / d yaw = <e_perp, n> only). n is itself a central difference of
    # a field with a 1/30 rad sigmoid; its derivative is mostly that sigmoid's edges.
    caap_position_gradient: bool = False
    # Ours: the row's pose gradient in full (True), or its yaw component alone (False: the
    # row turns the camera and leaves the speed to the task and the safety row, as CAAP's
    # default). In full, driving past what the camera looks at lowers I (d h_p / d forward
    # about -2.4 per m at h_p ~ 0, scripts/ap_trace_rows.py), so the row itself caps v.
    # Default False (was True) since the full-setting ours-only runs of 2026-12-21 (default
    # setting otherwise, the same code, docs/simulator.md): full gradient 13/15 reached,
    # 1.06x safety-only's goal time (1.00-1.70); full + ours_yield_to_safety 14/15, 1.01x;
    # yaw only + ours_yield_to_safety 15/15, 1.00x (0.94-1.02).
    ours_position_gradient: bool = False
    # Trigger, the same for both perception methods: a perception row only in the periods
    # when some obstacle Gaussian within trigger_radius of the next `horizon` m of the A* path
    # has a normalised position std >= trigger_sigma (1 = prior); 0: a row every period
    # (the paper's formulation, unconditioned).
    trigger_sigma: float = 0.0
    trigger_radius: float = 0.8      # [m] (= the trajectory mask's largest ball, r_min + beta_1)
    # Trigger: count only the uncertain Gaussians whose surface faces the path point nearest
    # them (normal . (p - mu) > 0), i.e. those a camera on the path can observe at all. The
    # back faces of walls and furniture (outward normals pointing away from the path) stay at
    # the prior's uncertainty whatever the robot looks at; with them counted, some uncertain
    # Gaussian is always near the path and the trigger never closes (docs/simulator.md).
    # Gaussians without normals count as facing.
    trigger_facing: bool = False
    # No perception row in a period whose evaluation carries no information: for ours, no
    # masked Gaussian (|G_Omega| = 0) or I = 0 with a zero pose gradient (nothing of the mask
    # in view). Such a row reads h_p = -I_c with d h_p / d pose = 0: the QP can only meet it
    # by the slack, it never changes u, yet it was counted as binding and pulled mean h_p
    # down by I_c. True: the period has no row (h_p nan, binding False) and the trial reports
    # the share of periods with a row (row_share); False: the row is sent as before (the runs
    # before this setting). CAAP follows the same rule on its own: where its field is empty
    # (|grad I| <= CaapParams.min_gradient, n undefined) CaapValue.row() is None whatever this
    # is, as it always was.
    skip_empty_rows: bool = True
    # Ours: the perception row yields to the safety row. Each step the QP is first solved
    # without the perception row; if the safety row is active there (the barrier already
    # caps the speed below the nominal), the step is sent without the perception row.
    # Why (docs/simulator.md, scripts/ap_trace_steps.py): with the camera fixed to the body
    # the yaw-only row holds the heading on what it looks at; near an obstacle that heading
    # keeps d h_s / d forward < 0, the safety row drives v to 0, and the row, whose yaw
    # gradient is steep (-7 to -70 per rad at the image edge), keeps omega ~ 0 against pure
    # pursuit's turn because the slack that turning takes costs more than the tracking error
    # (room 2: at rest with h_s = 0 from 8 to 17.5 s). Information can only buy speed before
    # the barrier binds; once it binds the turn the task asks for is what frees the robot.
    # Default True (was False) with ours_position_gradient=False, from the same runs.
    ours_yield_to_safety: bool = True
    # QpParams.perception_min_h_s for both perception methods (the QP is shared): no
    # perception row while h_s is below this [m] (the ROS controller node's default is
    # 0.15); -inf: always a row (the runs before this setting).
    perception_min_h_s: float = -math.inf
    # Ours: the path the trajectory mask follows. 'plan': the A* path the robot follows (on
    # the risk-aware grid); 'plain': the A* path on the plain inflation, the way the robot
    # would go were the map certain (the paper's A* is on geometry): its uncertain Gaussians
    # are those whose observation opens that way.
    ours_mask_path: str = 'plan'
    # Ours: the row may not hold back a turn the task asks for. Where the step's answer
    # without the row turns (|omega| > 0.05 rad/s) and the row's answer turns less in that
    # direction, the answer without the row is sent (step_with_row). Off by default (tried:
    # docs/simulator.md).
    ours_keep_turn: bool = False
    # Both perception methods: the row is left out for progress_hold s once the robot has
    # moved < progress_min m in progress_window s (ProgressGuard; window 0: never, the runs
    # before this setting). Breaks CAAP's turn-in-place stall (docs/simulator.md).
    progress_window: float = 5.0
    progress_min: float = 0.1
    progress_hold: float = 5.0
    lambda_delta: float = 10.0
    gamma_p: float = 1.0
    gamma_s: float = 1.0             # RowGains.gamma_s: the safety row (g.e) v >= -gamma_s h_s
    # [m] position std of every Gaussian of the known-map reference (its prior carries the
    # information 1/known_std^2 - reg on top of the regulariser)
    known_std: float = 0.01
    seed: int = 0
    workers: int = 1
    cli: str = ''

    def __post_init__(self):
        from semsafe_ros.sim.scenes import KINDS
        bad = [m for m in self.methods if m not in ALL_METHODS]
        if bad:
            raise ValueError(f'{NAME}: unknown methods {bad}; choose from '
                             f'{", ".join(ALL_METHODS)}')
        bad = [k for k in self.kinds if k not in KINDS]
        if bad or not self.kinds:
            raise ValueError(f'{NAME}: unknown scene kinds {bad or "(none)"}; choose from '
                             f'{", ".join(KINDS)}')
        if self.dynamics not in GROUND_DYNAMICS:
            raise ValueError(f'{NAME}: unknown dynamics {self.dynamics!r}; choose from '
                             f'{", ".join(GROUND_DYNAMICS)}')
        if not (self.steps > 0 and self.dt > 0 and self.seeds > 0 and self.camera_every >= 1
                and self.actuator_delay >= 0 and self.camera_model in ('mesh', 'splat')
                and self.perception_every >= 1 and 0 < self.prior_fraction <= 1
                and self.prior_std > 0 and 0 <= self.unknown_fraction <= 1 and self.horizon > 0
                and self.info_noise_scale > 0 and 0 <= self.hfov_deg < 180
                and -90 < self.camera_pitch_deg < 90 and self.gamma_s > 0
                and 0 < self.known_std < self.prior_std
                and self.ours_mask_path in ('plan', 'plain') and self.replan_shorter >= 0
                and self.risk_std in ('max', 'normal') and self.risk_check in ('none', 'barrier')
                and math.isfinite(self.risk_check_margin)
                and self.progress_min >= 0
                and self.progress_hold >= 0 and math.isfinite(self.progress_window)):
            raise ValueError(f'{NAME}: invalid settings {self}')

    @classmethod
    def quick(cls, **kw):
        base = dict(kinds=('room',), seeds=1, steps=60, perception_every=10)
        base.update(kw)
        return cls(**base)

    @property
    def reg(self) -> float:
        return 1.0 / self.prior_std ** 2


# ---------------------------------------------------------------------------
# The partly known scene
# ---------------------------------------------------------------------------
def partial_prior(scene, fraction: float, unknown_fraction: float, seed: int):
    """The sparse prior map and the labels of the objects left out of it.

    ``fraction`` of the ground-truth splat's Gaussians (floor removed, kappa 1),
    without those of a random ``unknown_fraction`` of the non-wall objects, and
    with no information (``info`` zero): each has ``Sigma_pos = 1/reg I``.
    Deterministic in ``seed``.
    """
    from .closed_loop import controller_map
    g = controller_map(scene, semantic=False)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 8008]))
    objs = [o for o in scene.objects if scene.class_of(o.label) not in ('wall', 'floor')
            and o.label not in ('wall', 'floor')]
    drop = [o for o in objs if rng.random() < unknown_fraction]
    keep = rng.random(len(g)) < fraction
    for o in drop:
        top = float(o.center[2] + 0.5 * o.size[2])
        inside = o.footprint_contains(g.means[:, :2], margin=0.03) & (g.means[:, 2] <= top + 0.03)
        keep &= ~inside
    prior = g.subset(keep)
    prior.info = np.zeros((len(prior), 3, 3))
    prior.invalidate()
    return prior, [o.label for o in drop]


def start_map(scene, s: Settings, method: str, seed: int):
    """(map, labels left out) a trial of ``method`` starts from: the partial prior, or for the
    known-map reference the whole splat (floor removed) with every Gaussian's position std
    ``s.known_std`` (its information ``1/known_std^2 - reg`` on top of the regulariser)."""
    if method != KNOWN_MAP:
        return partial_prior(scene, s.prior_fraction, s.unknown_fraction, seed)
    prior, dropped = partial_prior(scene, 1.0, 0.0, seed)
    prior.info = np.broadcast_to((1.0 / s.known_std ** 2 - s.reg) * np.eye(3),
                                 (len(prior), 3, 3)).copy()
    prior.invalidate()
    return prior, dropped


def obstacles(gmap):
    """The Gaussians the barrier and the grid count: the height band (drops the mapped floor)."""
    z = gmap.means[:, 2]
    return gmap.subset((z >= OBSTACLE_Z[0]) & (z <= OBSTACLE_Z[1]))


def camera_intrinsics(s: Settings):
    """The simulated (and perceived) camera: ``width x height_px``, square pixels, horizontal
    FOV ``hfov_deg`` (0: fx = 131.25 px at 160 px wide, 62.7 deg)."""
    from semsafe_ros.sim.sensors import CameraIntrinsics
    f = (s.width * 131.25 / 160.0 if s.hfov_deg <= 0
         else 0.5 * s.width / math.tan(math.radians(0.5 * s.hfov_deg)))
    return CameraIntrinsics(s.width, s.height_px, f, f, (s.width - 1) / 2, (s.height_px - 1) / 2)


def information_noise(scale: float):
    """The information model's SensorNoise with every sigma times ``scale`` (None at 1:
    the mapper's and the utility's own default)."""
    if scale == 1.0:
        return None
    import dataclasses
    from semsafe_ros.render.information import SensorNoise
    d = SensorNoise()
    return dataclasses.replace(d, depth_sigma0=scale * d.depth_sigma0,
                               depth_sigma_quad=scale * d.depth_sigma_quad,
                               color_sigma=scale * d.color_sigma)


def perception_params_model(name: str):
    """``PerceptionParams(model=...)`` keyword for ``name`` ('auto': 'footprint' if supported)."""
    import dataclasses
    from semsafe_ros.perception.utility import PerceptionParams
    fields = {f.name for f in dataclasses.fields(PerceptionParams)}
    if 'model' not in fields:
        if name not in ('auto', 'exact'):
            raise ValueError(f"{NAME}: perception model {name!r} is not available "
                             '(PerceptionParams has no model field)')
        return {}
    if name == 'auto':
        try:
            PerceptionParams(model='footprint')
            return {'model': 'footprint'}
        except (ValueError, TypeError):
            return {}
    return {'model': name}


# ---------------------------------------------------------------------------
# One trial
# ---------------------------------------------------------------------------
@dataclass
class Trial:
    kind: str
    seed: int
    method: str
    t: np.ndarray                 # (K+1,)
    pose: np.ndarray              # (K+1, 4)
    h_s: np.ndarray               # (K,) bound_low at each step's state
    h_p: np.ndarray               # (K,) held perception barrier (nan: no row)
    delta: np.ndarray             # (K,) perception slack
    binding: np.ndarray           # (K,) bool: the perception row is active in the QP
    u: np.ndarray                 # (K, 2)
    u_ref: np.ndarray
    clearance: np.ndarray         # (K,) ground-truth clearance
    sigma_near: np.ndarray        # (K,) mean normalised uncertainty of the Gaussians within 1.5 m
    reached: bool
    goal_time: float              # inf when not reached
    collided: bool
    qp_failures: int
    replans: int
    perception_ms: np.ndarray
    map_ms: np.ndarray
    wall_s: float
    map_size: int
    dropped: List[str] = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    # (P,) bool, one per perception period (every perception_every-th step of a perception
    # method): whether that period's evaluation gave a row (empty for safety-only)
    period_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    empty_rows: int = 0           # periods whose row skip_empty_rows dropped (no information)
    # the barrier on the last map (run_trial(keep_barrier=True)): for figures of h_s = 0
    barrier: object = None


def ours_row(value, s: Settings):
    """The perception row (h_p, grad) ours sends for ``value``, or None: no row for an
    evaluation without information when ``s.skip_empty_rows``."""
    if s.skip_empty_rows and value.empty:
        return None
    h_p, grad = value.row()
    if not s.ours_position_gradient:
        grad = np.asarray(grad, float) * np.array([0.0, 0.0, 0.0, 1.0])
    return h_p, grad


class _Maps:
    """The current map and everything derived from it (rebuilt after each fused frame)."""

    def __init__(self, s: Settings, bounds, barrier_radius: Optional[float] = None):
        from semsafe_ros.control.planner import GridParams, OccupancyGrid
        from semsafe_ros.control.risk_grid import RiskGrid
        from semsafe_ros.map import GaussianMap, PositionUncertainty
        from semsafe_ros.safety.barrier import BarrierParams
        self.s = s
        self.unc = PositionUncertainty(reg=s.reg)
        # the car's barrier is that of its body's balls (control.body), the others' of a ball
        self.bp = BarrierParams(epsilon=s.epsilon, margin=s.margin, uncertainty=self.unc,
                                robot_radius=s.robot_radius if barrier_radius is None
                                else barrier_radius)
        gp = GridParams(resolution=0.1, z_min=OBSTACLE_Z[0], z_max=OBSTACLE_Z[1],
                        opacity_min=0.1, robot_radius=s.robot_radius,
                        inflation_margin=s.inflation_margin, risk_inflation=s.risk_inflation,
                        risk_step=0.1, risk_max=0.5)
        lo, hi = bounds
        self.grid = OccupancyGrid.from_map(GaussianMap.empty(), gp,
                                           bounds=(lo[0], lo[1], hi[0], hi[1]))
        self.risk = RiskGrid(self.grid, self.bp, std=s.risk_std,
                             check=s.risk_check == 'barrier', height=s.height,
                             check_margin=s.risk_check_margin)
        self.gmap = None
        self.barrier = None

    def update(self, gmap):
        from semsafe_ros.safety.barrier import SafetyBarrier
        obs = obstacles(gmap)
        self.gmap = obs
        self.barrier = SafetyBarrier(obs, self.bp)
        self.risk.update(obs, self.barrier)


def plain_path(planner, xy, goal_xy) -> Optional[np.ndarray]:
    """The A* path from xy to the goal on ``planner``'s grid with the plain inflation (the
    risk-aware radii off: the way the robot would go were the map certain), or None."""
    with planner.grid.plain_inflation():
        r = planner.astar.plan(xy, goal_xy)
    return r.poses if r.ok else None


def _path_ahead(path: Optional[np.ndarray], xy, horizon: float, z: float) -> Optional[np.ndarray]:
    """The next ``horizon`` metres of the path from its point closest to xy, as (K, 3) at z."""
    if path is None or len(path) == 0:
        return None
    P = np.asarray(path, float)[:, :2]
    k = int(np.argmin(np.linalg.norm(P - xy, axis=1)))
    P = np.vstack([np.asarray(xy, float)[None], P[k:]])
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    cum = np.r_[0.0, np.cumsum(seg)]
    P = P[cum <= horizon + 1e-9]
    return np.column_stack([P, np.full(len(P), z)])


def sensing(scene, s: Settings, prior, seed: int):
    """(world, camera, mount, fusion, maps) of a trial: the simulated robot (``s.dynamics``)
    with its RGB-D camera and depth noise, the mapper with the prior loaded, and the maps
    derived from it (not yet updated from the mapper's map)."""
    from semsafe_ros.control.body import footprint_of
    from semsafe_ros.mapping.fusion import FusionParams, GaussianFusion
    from semsafe_ros.render.camera import PinholeCamera
    from semsafe_ros.sim.sensors import CameraMount, DepthNoise
    from semsafe_ros.sim.world import ActuatorParams, WorldConfig, build_world
    intr = camera_intrinsics(s)
    mount = CameraMount(pitch=math.radians(s.camera_pitch_deg))
    cfg = WorldConfig(dt=s.dt, camera=intr, mount=mount, seed=seed,
                      actuator=ActuatorParams(delay=s.actuator_delay),
                      camera_model=s.camera_model,
                      noise=DepthNoise(sigma_0=0.002, sigma_2=0.0019, dropout=0.01,
                                       max_range=s.max_range))
    dyn_kw = {'v_max': s.v_des} if s.dynamics == 'unicycle' else {}
    world = build_world(scene, s.dynamics, height=s.height, robot_radius=s.robot_radius,
                        config=cfg, **dyn_kw)
    cam = PinholeCamera(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height)
    body = footprint_of(world.dyn, s.robot_radius)
    fusion = GaussianFusion(FusionParams(voxel_size=s.voxel_size, pixel_stride=2,
                                         max_depth=s.max_range, torch_threads=1,
                                         tangent_position_std=s.tangent_position_std),
                            noise=information_noise(s.info_noise_scale))
    fusion.load_prior(prior)
    return world, cam, mount, fusion, _Maps(s, (scene.bounds[0], scene.bounds[1]),
                                            None if body is None else body.ball_radius)


def run_trial(s: Settings, kind: str, seed: int, method: str, progress=None,
              keep_barrier: bool = False) -> Trial:
    """One closed-loop run of ``method`` in scene (kind, seed); with ``keep_barrier`` the
    trial keeps the safety barrier of its last map (``Trial.barrier``)."""
    import torch
    from semsafe_ros.control.actuation import ackermann_drive
    from semsafe_ros.control.body import critical_point, footprint_of
    from semsafe_ros.control.cbf_qp import CbfQpController, QpParams
    from semsafe_ros.control.closed_loop import GoalNominal
    from semsafe_ros.control.nominal import PurePursuit
    from semsafe_ros.control.planner import ReplanningPlanner
    from semsafe_ros.control.progress import ProgressGuard, ProgressParams
    from semsafe_ros.control.recovery import BackUpRecovery, RecoveryParams
    from semsafe_ros.control.rows import RowGains
    from semsafe_ros.perception.caap import CaapField, CaapParams, normalised_uncertainty
    from semsafe_ros.perception.pose import CameraMount as PerceptionMount
    from semsafe_ros.sim.scenes import make_scene

    if method not in ALL_METHODS:
        raise ValueError(f'{NAME}: unknown method {method!r}')
    torch.set_num_threads(1)
    t_wall = time.perf_counter()
    scene = make_scene(kind, seed)
    prior, dropped = start_map(scene, s, method, seed)
    world, cam, mount, fusion, maps = sensing(scene, s, prior, seed)
    intr, info_noise = camera_intrinsics(s), fusion.noise
    dyn = world.dyn
    body = footprint_of(dyn, s.robot_radius)   # the car's balls; None: one ball
    offsets = (0.0,) if body is None else body.offsets
    maps.update(fusion.map)
    goal = np.asarray(scene.goal, float)
    nominal = GoalNominal(dyn, goal, planner=ReplanningPlanner(maps.grid,
                                                              shorter_by=s.replan_shorter),
                          pursuit=PurePursuit(lookahead=s.lookahead, v_des=s.v_des,
                                              goal_tolerance=0.5 * s.goal_tolerance))
    ctrl = CbfQpController(dyn, QpParams(dt=s.dt, lambda_delta=s.lambda_delta,
                                         gains=RowGains(gamma_s=s.gamma_s, gamma_p=s.gamma_p),
                                         perception_min_h_s=s.perception_min_h_s))
    # The perception camera is the simulator's: same intrinsics, same mount on the base.
    p_mount = PerceptionMount(matrix=mount.T_base_camera())
    cam_offset = float(mount.xyz[0])
    caap_params = CaapParams(fov=2 * math.atan2(intr.width / 2, intr.fx),
                             position_gradient=s.caap_position_gradient)
    model_kw = perception_params_model(s.perception_model) if method == 'ours' else {}
    if method == 'ours':   # the same for every evaluation of the trial
        from semsafe_ros.perception.utility import PerceptionParams, PerceptionUtility
        p_params = PerceptionParams(info_threshold=s.info_threshold, reg=s.reg,
                                    gradient=s.gradient, **model_kw)

    def perceive(x, pose):
        if method == 'caap':   # the value: its row_at(pose) is sent each step until the next
            fld = CaapField.from_map(maps.gmap, maps.unc, caap_params, camera_offset=cam_offset)
            return fld.evaluate(pose)
        mask_path = (plain_path(nominal.planner, x[:2], goal[:2])
                     if s.ours_mask_path == 'plain' else nominal.path)
        path = _path_ahead(mask_path, x[:2], s.horizon, s.height)
        if path is None or len(maps.gmap) == 0:
            return None
        # Only what the camera can reach is handed to the renderer (the map is rebuilt
        # every frame, so the utility is too).
        near = np.linalg.norm(maps.gmap.means[:, :2] - pose[:2], axis=1) <= s.max_range + 0.5
        if not near.any():
            return None
        util = PerceptionUtility(maps.gmap.subset(near), camera=cam, mount=p_mount,
                                 noise=info_noise, params=p_params,
                                 min_rho_fn=maps.barrier.min_rho)
        value = util.evaluate(pose, path=path)
        out = ours_row(value, s)
        if out is None:
            counts['empty'] += 1
        return out

    T, P, HS, HP, D, B, U, UR, CL, SG, PMS, MMS = [0.0], [world.pose()], [], [], [], [], [], \
        [], [], [], [], []
    failures, goal_t, row, perception_errors, yielded = 0, math.inf, None, 0, 0
    # the methods without a perception row have nothing to yield (window 0: never)
    guard = ProgressGuard(ProgressParams(s.progress_window if method in PERCEIVING else 0.0,
                                         s.progress_min, s.progress_hold))
    held_for_progress = 0   # steps whose row was left out for want of progress
    counts = {'empty': 0}   # ours: periods without a row for want of information
    periods = []            # per perception period: a row or not
    caap_value = None   # CAAP: the last evaluation; its row_at(pose) each step in between
    sigma = normalised_uncertainty(maps.gmap, maps.unc)
    back = int(round(s.stall_time / s.dt))   # steps in the stall window
    recovery = (BackUpRecovery(dyn, RecoveryParams(hold_time=s.backup_hold))
                if body is not None else None)
    for k in range(s.steps):
        x = world.x
        pose = world.pose()
        if k % s.camera_every == 0 and method != KNOWN_MAP:   # the reference has nothing to learn
            tm = time.perf_counter()
            fr = world.observe()
            fusion.integrate(fr.rgb, fr.depth, cam, fr.T_world_camera)
            maps.update(fusion.map)
            sigma = normalised_uncertainty(maps.gmap, maps.unc)
            MMS.append(1e3 * (time.perf_counter() - tm))
        u_ref = nominal(x)
        # the car: the lowest of its body's balls, and the row there
        bv, offset = critical_point(maps.barrier.evaluate, x, offsets, dyn.z)
        if recovery is not None:
            u_ref = recovery.update(k * s.dt, x, u_ref, bv.bound_low, bv.grad, offset)
        if method in PERCEIVING and k % s.perception_every == 0:
            tp = time.perf_counter()
            try:
                row = (perceive(x, pose)
                       if uncertain_ahead(x, nominal.path, maps.gmap, sigma, s) else None)
                if method == 'caap':
                    caap_value, row = row, None if row is None else row.row()
            except (ValueError, RuntimeError) as e:   # no row this period, the loop goes on
                row = caap_value = None
                perception_errors += 1
                if perception_errors == 1 and progress:
                    progress(f'{NAME}: {kind} {seed} {method}: perception failed ({e}); '
                             'no perception row until it succeeds')
            PMS.append(1e3 * (time.perf_counter() - tp))
            periods.append(row is not None)
        elif caap_value is not None:   # CAAP between refreshes: n held, h_p at this heading
            row = caap_value.row_at(pose)
        may_perceive = guard.update(k * s.dt, x[:2])
        held_for_progress += int(row is not None and not may_perceive)
        r, sent = step_with_row(ctrl, x, u_ref, bv, row if may_perceive else None,
                                method == 'ours' and s.ours_yield_to_safety,
                                keep_turn=method == 'ours' and s.ours_keep_turn,
                                safety_offset=offset)
        yielded += int(row is not None and may_perceive and sent is None)
        failures += int(not r.ok)
        rec = (world.step_drive(ackermann_drive(dyn, x, r.u, s.dt, stop=r.stop))
               if s.dynamics == 'ackermann' else world.step(r.u))
        near = np.linalg.norm(maps.gmap.means[:, :2] - pose[:2], axis=1) < 1.5
        SG.append(float(sigma[near].mean()) if near.any() else math.nan)
        HS.append(bv.bound_low)
        HP.append(math.nan if sent is None else float(sent[0]))
        D.append(r.delta)
        B.append('perception' in r.active)
        U.append(r.u)
        UR.append(u_ref)
        T.append(rec.t)
        P.append(world.pose())
        CL.append(rec.contact.clearance)
        if np.linalg.norm(world.pose()[:2] - goal[:2]) <= s.goal_tolerance:
            goal_t = rec.t
            break
        if len(P) > back and np.linalg.norm(P[-1][:2] - P[-1 - back][:2]) < 0.1:
            break     # stalled (deadlock or no path): the goal time stays infinite
    tr = Trial(kind, seed, method, np.array(T), np.array(P), np.array(HS), np.array(HP),
               np.array(D), np.array(B, bool), np.array(U), np.array(UR), np.array(CL),
               np.array(SG), math.isfinite(goal_t), goal_t, world.collided, failures,
               nominal.planner.replans, np.array(PMS), np.array(MMS),
               time.perf_counter() - t_wall, len(maps.gmap), dropped,
               period_rows=np.array(periods, bool), empty_rows=counts['empty'],
               barrier=maps.barrier if keep_barrier else None)
    tr.summary = summarise_trial(tr)
    if s.dynamics != 'unicycle':   # u[0] is an acceleration there, not a speed
        tr.summary['slowed_fraction'] = math.nan
    tr.summary['perception_errors'] = perception_errors
    # steps whose row was held back because the safety row binds (ours_yield_to_safety)
    tr.summary['yielded_fraction'] = yielded / max(len(tr.h_s), 1)
    tr.summary['plan_fallbacks'] = nominal.planner.fallbacks   # plans on the plain inflation
    # steps whose row was left out by the ProgressGuard, and how often it cut in
    tr.summary['progress_held_fraction'] = held_for_progress / max(len(tr.h_s), 1)
    tr.summary['progress_stalls'] = guard.stalls
    tr.summary['backups'] = recovery.backups if recovery is not None else 0
    if method == 'ours':
        tr.summary['perception_model'] = model_kw.get('model', 'exact')
    if progress:
        sm = tr.summary
        progress(f'{NAME}: {kind} {seed} {method}: reached={tr.reached} '
                 f'time={sm["goal_time"]:.1f} s speed={sm["mean_speed"]:.3f} '
                 f'h_s={sm["mean_h_s"]:.3f} h_p={sm["mean_h_p"]:.3g} wall={tr.wall_s:.0f} s')
    return tr


def step_with_row(ctrl, x, u_ref, bv, row, yield_to_safety: bool, keep_turn: bool = False,
                  safety_offset: float = 0.0):
    """(QP result, the perception row it was given or None) for one control step.

    With ``yield_to_safety`` and a row, the step is first solved without it; when the safety
    row is active in that answer (the barrier caps the input the task asks for) that answer
    is sent and the row is not: information is sought only where the barrier leaves the
    nominal free (:attr:`Settings.ours_yield_to_safety`). With ``keep_turn`` the answer
    without the row is also sent where it turns (|omega| > 0.05 rad/s, unicycle) and the
    row's answer turns less that way (:attr:`Settings.ours_keep_turn`). ``safety_offset``:
    the car's body point ``bv`` was evaluated at (:func:`semsafe_ros.control.body.critical_point`)."""
    r0 = None
    if row is not None and (yield_to_safety or keep_turn):
        r0 = ctrl.step(x, u_ref, bv, perception=None, safety_offset=safety_offset)
        if yield_to_safety and 'safety' in r0.active:
            return r0, None
    r = ctrl.step(x, u_ref, bv, perception=row, safety_offset=safety_offset)
    if keep_turn and r0 is not None and abs(r0.u[1]) > 0.05 \
            and (r.u[1] - r0.u[1]) * math.copysign(1.0, r0.u[1]) < -1e-6:
        return r0, None
    return r, (row if row is not None and r.h_p is not None else None)


@contextmanager
def recorded_steps(record):
    """Within the block every control step of :func:`run_trial` also calls
    ``record(x, u_ref, bv, row, result, sent)`` (the state, the nominal, the barrier value, the
    perception row offered, the QP result and the row it was given): what the trace scripts
    print. Not thread-safe (it swaps the module's :func:`step_with_row`)."""
    global step_with_row
    step = step_with_row

    def recording(ctrl, x, u_ref, bv, row, yield_to_safety, keep_turn=False, **kw):
        r, sent = step(ctrl, x, u_ref, bv, row, yield_to_safety, keep_turn, **kw)
        record(x, u_ref, bv, row, r, sent)
        return r, sent
    step_with_row = recording
    try:
        yield
    finally:
        step_with_row = step


def trial_parser(description: str) -> argparse.ArgumentParser:
    """The arguments of a one-trial diagnostic script (scripts/ap_*.py): scene kind, seed,
    method and ``--set KEY=VALUE`` overrides of :class:`Settings` (:func:`trial_settings`)."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument('kind')
    p.add_argument('seed', type=int)
    p.add_argument('method', choices=ALL_METHODS)
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE')
    return p


def trial_settings(args) -> Settings:
    """The :class:`Settings` of a :func:`trial_parser` command line."""
    from semsafe_ros.cli.experiment import parse_overrides
    return Settings(**parse_overrides(Settings, args.set))


def uncertain_ahead(x, path, gmap, sigma, s: Settings) -> bool:
    """The perception trigger: True when ``trigger_sigma`` is 0 (a row every period), else
    whether a Gaussian of ``gmap`` within ``trigger_radius`` (planar) of the next ``horizon``
    m of ``path`` (from the robot's position ``x[:2]`` on) has normalised std
    ``sigma >= trigger_sigma`` (``sigma``: per Gaussian of ``gmap``); with
    ``trigger_facing`` only such a Gaussian whose normal faces its nearest path point (at the
    robot's height) counts."""
    if s.trigger_sigma <= 0:
        return True
    ahead = _path_ahead(path, np.asarray(x, float)[:2], s.horizon, s.height)
    if ahead is None or len(gmap) == 0:
        return False
    xy = gmap.means[:, :2]
    cand = np.nonzero(sigma >= s.trigger_sigma)[0]
    if len(cand) == 0:
        return False
    pts = ahead[:, :2]
    lo, hi = pts.min(axis=0) - s.trigger_radius, pts.max(axis=0) + s.trigger_radius
    c = cand[np.all((xy[cand] >= lo) & (xy[cand] <= hi), axis=1)]
    if len(c) == 0:
        return False
    d2all = ((xy[c, None, :] - pts[None, :, :]) ** 2).sum(axis=2)
    near = d2all.min(axis=1) <= s.trigger_radius ** 2
    if not near.any():
        return False
    if not s.trigger_facing or gmap.normals is None:
        return True
    c, d2all = c[near], d2all[near]
    p = pts[np.argmin(d2all, axis=1)]             # the nearest path point of each
    to_path = np.column_stack([p - xy[c], s.height - gmap.means[c, 2]])
    return bool((np.sum(gmap.normals[c] * to_path, axis=1) > 0).any())


def summarise_trial(tr: Trial) -> dict:
    step = np.linalg.norm(np.diff(tr.pose[:, :2], axis=0), axis=1)
    length = float(step.sum())
    t_end = float(tr.t[-1])
    hp = tr.h_p[np.isfinite(tr.h_p)]
    return {
        'kind': tr.kind, 'seed': tr.seed, 'method': tr.method, 'reached': tr.reached,
        'goal_time': tr.goal_time, 'path_length': length,
        'mean_speed': length / max(t_end, 1e-9),
        'mean_h_s': float(np.mean(tr.h_s)), 'min_h_s': float(np.min(tr.h_s)),
        'mean_h_p': float(np.mean(hp)) if len(hp) else math.nan,
        'perception_rows': int(len(hp)),
        # share of the perception periods whose evaluation gave a row (nan: no periods)
        'row_share': float(np.mean(tr.period_rows)) if len(tr.period_rows) else math.nan,
        'perception_periods': int(len(tr.period_rows)),
        'empty_rows_skipped': int(tr.empty_rows),
        'binding_fraction': float(np.mean(tr.binding)) if len(tr.binding) else 0.0,
        'relaxed_fraction': float(np.mean(tr.delta > 1e-6)) if len(tr.delta) else 0.0,
        # steps where the QP drove > 0.05 m/s slower than the nominal (a barrier row binding)
        'slowed_fraction': float(np.mean(tr.u[:, 0] < tr.u_ref[:, 0] - 0.05)) if len(tr.u)
        else 0.0,
        'mean_sigma_near': float(np.nanmean(tr.sigma_near)) if np.isfinite(tr.sigma_near).any()
        else math.nan,
        'min_clearance': float(np.min(tr.clearance)), 'collided': tr.collided,
        'qp_failures': tr.qp_failures, 'replans': tr.replans, 'steps': len(tr.h_s),
        'perception_ms_median': float(np.median(tr.perception_ms)) if len(tr.perception_ms)
        else math.nan,
        'map_ms_median': float(np.median(tr.map_ms)) if len(tr.map_ms) else math.nan,
        'wall_s': tr.wall_s, 'map_size': tr.map_size, 'unknown_objects': tr.dropped,
    }


# ---------------------------------------------------------------------------
# The experiment
# ---------------------------------------------------------------------------
def _task(args):
    s, kind, seed, method = args
    return run_trial(s, kind, seed, method)


def run(s: Settings, out_dir, progress=print) -> dict:
    out = Output(out_dir, NAME)
    tasks = [(s, kind, seed, m) for kind in s.kinds for seed in range(s.seed, s.seed + s.seeds)
             for m in s.methods]
    trials: List[Trial] = []
    t0 = time.perf_counter()
    if s.workers > 1 and len(tasks) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor
        with ProcessPoolExecutor(s.workers, mp_context=mp.get_context('fork')) as ex:
            for i, tr in enumerate(ex.map(_task, tasks)):
                trials.append(tr)
                _report(progress, tr, i, len(tasks), t0)
                _partial(out, s, trials)
    else:
        for i, task in enumerate(tasks):
            tr = _task(task)
            trials.append(tr)
            _report(progress, tr, i, len(tasks), t0)
            _partial(out, s, trials)
    table, results, notes = tables(s, trials)
    _figures(out, s, trials)
    settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(s).items()}
    return out.finish('Trajectory-relevant active perception against CAAP-style and '
                      'safety-only (paper Fig. 2)', settings, table, results, notes)


def _report(progress, tr: Trial, i, n, t0):
    sm = tr.summary
    progress(f'{NAME}: {i + 1}/{n} {tr.kind} {tr.seed} {tr.method}: reached={tr.reached} '
             f'time={sm["goal_time"]:.1f} s speed={sm["mean_speed"]:.3f} '
             f'h_s={sm["mean_h_s"]:.3f} h_p={sm["mean_h_p"]:.3g} '
             f'(trial {tr.wall_s:.0f} s, total {time.perf_counter() - t0:.0f} s)')


def _partial(out: Output, s: Settings, trials):
    table, _, _ = tables(s, trials)
    (out.dir / 'partial.md').write_text(f'{len(trials)} trials done\n\n' + table)


def _median(v):
    v = np.asarray(v, float)
    return float(np.median(v)) if len(v) else math.nan


def tables(s: Settings, trials: List[Trial]):
    """(markdown table, per-trial results, notes with the targets) from the trials."""
    results = [t.summary for t in trials]
    rows, agg = [], {}
    groups = [(k, [t for t in trials if t.kind == k]) for k in s.kinds] + [('all', trials)]
    for kind, ts in groups:
        if kind == 'all' and len(s.kinds) < 2:
            continue
        for m in s.methods:
            tm = [t.summary for t in ts if t.method == m]
            if not tm:
                continue
            a = {'goal_time': _median([r['goal_time'] for r in tm]),
                 'path_length': _median([r['path_length'] for r in tm]),
                 'mean_speed': _median([r['mean_speed'] for r in tm]),
                 'mean_h_s': _median([r['mean_h_s'] for r in tm]),
                 # over the runs with a row (a run without any has mean h_p nan)
                 'mean_h_p': _median([r['mean_h_p'] for r in tm
                                      if np.isfinite(r['mean_h_p'])]) if m in PERCEIVING
                 else math.nan,
                 'no_row_runs': sum(not np.isfinite(r['mean_h_p']) for r in tm),
                 'row_share': _median([r.get('row_share', math.nan) for r in tm])
                 if m in PERCEIVING else math.nan,
                 'reached': sum(r['reached'] for r in tm), 'n': len(tm),
                 'collisions': sum(r['collided'] for r in tm),
                 'min_clearance': float(min(r['min_clearance'] for r in tm)),
                 'binding': _median([r['binding_fraction'] for r in tm]),
                 'sigma': _median([r['mean_sigma_near'] for r in tm])}
            agg[(kind, m)] = a
            rows.append([kind, m, a['goal_time'], a['path_length'], a['mean_speed'], a['mean_h_s'],
                         a['mean_h_p'], a['row_share'], f'{a["reached"]}/{a["n"]}', a['collisions'],
                         a['min_clearance'], a['binding'], a['sigma']])
    table = markdown_table(['scenes', 'method', 'goal time [s]', 'path length [m]',
                            'mean speed [m/s]', 'mean h_s', 'mean h_p', 'row share', 'reached',
                            'collisions', 'min clearance [m]', 'perception binding',
                            'sigma near'], rows)
    lines = [f'Medians over {s.seeds} seed(s) per scene kind (seeds {s.seed}..'
             f'{s.seed + s.seeds - 1}); a run that does not reach the goal within '
             f'{s.steps * s.dt:g} s counts as an infinite goal time (shown as —). '
             'mean h_p: the held perception barrier of the method over the steps with a row, '
             'its median over the runs that had one '
             '(ours: I - I_c; CAAP: <heading, n> - cos 45 deg; not comparable in scale). '
             'row share: fraction of the perception periods (every '
             f'{s.perception_every} steps) with a row'
             + (' (a period whose evaluation has no information, ours: no masked Gaussian or '
                'I = 0 with a zero gradient, CAAP: grad I = 0, has none)'
                if s.skip_empty_rows else
                ' (ours sends its row also without information: skip_empty_rows=False)')
             + '. perception binding: fraction of steps where the perception row is active in '
             'the QP. sigma near: mean normalised position std (1 = prior) of the map\'s '
             'Gaussians within 1.5 m of the robot.', '']
    lines.append('Targets (issue 8): goal time at least 30% below safety-only and at least 10% '
                 'below CAAP, mean h_p >= 0, on every scene kind:')
    lines.append('')
    for kind, ts in groups:
        if kind == 'all' and len(s.kinds) < 2:
            continue
        o, c, n = (agg.get((kind, m)) for m in METHODS)
        parts = []
        if o and n:
            parts.append(_target('vs safety-only', o['goal_time'], n['goal_time'], 0.30))
        if o and c:
            parts.append(_target('vs CAAP', o['goal_time'], c['goal_time'], 0.10))
        if o:
            ok = o['mean_h_p'] >= 0
            none = (f', {o["no_row_runs"]} of {o["n"]} runs without any row left out'
                    if o['no_row_runs'] else '')
            parts.append(f'median mean h_p {o["mean_h_p"]:.3g} ({"met" if ok else "not met"}'
                         f'{none})')
        km = agg.get((kind, KNOWN_MAP))
        if km and n:
            parts.append(_known_map_bound(km['goal_time'], n['goal_time'],
                                          _paired_ratios([t.summary for t in ts], KNOWN_MAP,
                                                         'safety-only')))
        if parts:
            lines.append(f'- {kind}: ' + '; '.join(parts))
    lines += ['', 'Per run (the runs behind the medians):', '']
    lines += [f'- {line}' for line in paired_report(results).splitlines()]
    notes = '\n'.join(lines) + '\n\n' + _setup_note(s)
    return table, results, notes


def paired_report(results) -> str:
    """Per-run comparisons behind the medians, from the per-trial summaries (``results``: the
    list in results.json, or a run's output folder): runs reached, each method's goal time
    over safety-only's in the runs both reached, and the runs only one of them reached.

    ``python -c "from semsafe_ros.experiments.active_perception import paired_report;
    print(paired_report('runs/experiments/active-perception'))"``
    """
    import json
    import pathlib
    if isinstance(results, (str, pathlib.Path)):
        results = json.loads((pathlib.Path(results) / 'results.json').read_text())['results']
    by = {(r['kind'], r['seed'], r['method']): r for r in results}
    lines = []
    for m in ALL_METHODS:
        rs = [r for k, r in by.items() if k[2] == m]
        if not rs:
            continue
        line = (f'{m}: reached {sum(r["reached"] for r in rs)}/{len(rs)}, median speed '
                f'{_median([r["mean_speed"] for r in rs]):.3f} m/s')
        if 'slowed_fraction' in rs[0] and np.isfinite(rs[0]['slowed_fraction']):
            line += f', median slowed_fraction {_median([r["slowed_fraction"] for r in rs]):.3f}'
        if m in PERCEIVING:
            hp = [r['mean_h_p'] for r in rs if np.isfinite(r.get('mean_h_p', math.nan))]
            if hp:
                line += f', median mean h_p {_median(hp):.3g}'
            share = [r['row_share'] for r in rs if np.isfinite(r.get('row_share', math.nan))]
            if share:
                line += f', median row share {_median(share):.2f}'
            line += (', median binding '
                     f'{_median([r.get("binding_fraction", math.nan) for r in rs]):.2f}')
        if m != 'safety-only':
            both, only_m, only_s = _paired_ratios(results, m, 'safety-only'), 0, 0
            for (kind, seed, mm), r in by.items():
                ref = by.get((kind, seed, 'safety-only'))
                if mm == m and ref is not None:
                    only_m += int(r['reached'] and not ref['reached'])
                    only_s += int(ref['reached'] and not r['reached'])
            if both:
                line += (f'; goal time / safety-only\'s in the {len(both)} runs both reached: '
                         f'median {_median(both):.2f} (range {min(both):.2f}-{max(both):.2f})')
            line += f'; reached where safety-only did not: {only_m}, the reverse: {only_s}'
            if m == 'ours':   # and against CAAP, run by run
                vs = _paired_ratios(results, 'ours', 'caap')
                if vs:
                    line += (f'; goal time / CAAP\'s in the {len(vs)} runs both reached: median '
                             f'{_median(vs):.2f} (range {min(vs):.2f}-{max(vs):.2f})')
        lines.append(line)
    return '\n'.join(lines)


def _paired_ratios(results, a: str, b: str) -> List[float]:
    """Goal time of method ``a`` over ``b``'s in each scene both reached (``results``: the
    per-trial summaries)."""
    by = {(r['kind'], r['seed'], r['method']): r for r in results}
    return [r['goal_time'] / by[(k, s, b)]['goal_time'] for (k, s, m), r in by.items()
            if m == a and r['reached'] and (k, s, b) in by and by[(k, s, b)]['reached']]


def _known_map_bound(known, safety_only, paired=()):
    """The targets' line for the known-map reference: the lowest ratio to safety-only's median
    goal time that perception could buy (a method no faster than known-map in any run has a
    median no lower than known-map's), and the per-run ratios behind it."""
    per_run = (f'; per run {_median(paired):.2f}, {min(paired):.2f}-{max(paired):.2f} over '
               f'{len(paired)}' if len(paired) else '')
    if not (math.isfinite(known) and math.isfinite(safety_only)):
        return f'known-map bound: not comparable (a median run did not reach the goal{per_run})'
    r = known / safety_only
    return (f'known-map bound {r:.2f} ({known:.1f} s{per_run}: with the map known no perception '
            f'method can be more than {100 * (1 - r):.0f}% faster than safety-only in the median'
            + ('; the 30% target is out of reach here)' if r > 0.7 else ')'))


def _target(label, ours, other, need):
    if not math.isfinite(ours) and not math.isfinite(other):
        return f'{label}: neither median run reached the goal (not comparable)'
    if not math.isfinite(other):
        return (f'{label}: ours {ours:.1f} s, the other\'s median run did not reach the goal '
                '(met, but no ratio to report)')
    if not math.isfinite(ours):
        return (f'{label}: ours did not reach the goal in the median run, the other in '
                f'{other:.1f} s (not met)')
    cut = 1.0 - ours / other
    change = f'{100 * cut:.0f}% shorter' if cut >= 0 else f'{-100 * cut:.0f}% longer'
    return (f'{label}: {change} ({ours:.1f} s against {other:.1f} s; target '
            f'{100 * need:.0f}% shorter: {"met" if cut >= need else "not met"})')


def _setup_note(s: Settings) -> str:
    model = perception_params_model(s.perception_model).get('model', 'exact')
    c = camera_intrinsics(s)
    hfov = math.degrees(2 * math.atan2(c.width / 2, c.fx))
    trig = ('a perception row every period' + (' with information' if s.skip_empty_rows
                                                else '')
            if s.trigger_sigma <= 0 else
            f'a perception row only while a Gaussian within {s.trigger_radius} m of the path '
            f'ahead has normalised std >= {s.trigger_sigma}'
            + (' and faces the path' if s.trigger_facing else ''))
    risk = (' + each Gaussian\'s AV@R uncertainty term (0.1 m classes, <= 0.5 m; the plain '
            'inflation where that leaves no path)' if s.risk_inflation else '')
    if s.dynamics == 'ackermann':
        from semsafe_ros.control.body import footprint_of
        from semsafe_ros.control.dynamics import Ackermann
        car = Ackermann()
        body = footprint_of(car, s.robot_radius)
        robot = (f'Ackermann car (wheelbase {car.wheelbase} m, v in [{car.v_min}, {car.v_max}] '
                 f'm/s, |steer| <= {car.steer_max} rad, dt = {s.dt} s, actuator delay '
                 f'{s.actuator_delay} s; its body {body.count} balls of {body.ball_radius:.3f} m, '
                 'the HOCBF safety row at the lowest'
                 + (f'; backs up after {s.backup_hold:g} s held against the barrier'
                    if s.backup_hold > 0 else '') + ')')
    else:
        robot = f'Unicycle (v <= {s.v_des} m/s, |omega| <= 1.5 rad/s, dt = {s.dt} s)'
    return (f'{robot}, A* '
            f'(0.1 m grid, inflation r + {s.inflation_margin} m{risk}) replanned as the map '
            'grows + pure pursuit, '
            f'composite barrier (c = {1 - s.epsilon:.2f}, margin {s.margin}, r = '
            f'{s.robot_radius} m, bound_low) + CBF-QP (piqp, lambda_delta = {s.lambda_delta}, '
            f'gamma_s = {s.gamma_s:g}, gamma_p = {s.gamma_p}). Prior: '
            f'{100 * s.prior_fraction:.0f}% of the '
            f'ground-truth splat, {100 * s.unknown_fraction:.0f}% of the non-wall objects left '
            f'out, no information (std {s.prior_std} m); online mapping (voxel {s.voxel_size} m) '
            f'of a {s.width}x{s.height_px} RGB-D frame ({hfov:.1f} deg horizontal FOV, '
            + (f'pitched {s.camera_pitch_deg:g} deg down, ' if s.camera_pitch_deg else '')
            + f'{s.max_range} m range) every {s.camera_every} steps, information model noise x '
            f'{s.info_noise_scale:g} (one view carries 1/{s.info_noise_scale ** 2:g} of the '
            f'independent-pixel information); perception '
            f'row every {s.perception_every} steps (ours: held between; CAAP: n held, h_p at '
            f'the current heading), mask on the next {s.horizon} '
            f'm of the A* path, I_c = {s.info_threshold}, information model {model!r} (gradient '
            f'{s.gradient!r}), ours\' row with '
            f'{"its full pose gradient" if s.ours_position_gradient else "its yaw part alone"}'
            f'{", held back where the safety row binds" if s.ours_yield_to_safety else ""}, '
            f'{trig}. A run ends at the goal, at the time limit or when it has '
            f'moved < 0.1 m in {s.stall_time:g} s. Ground truth from the scene meshes.')


def _figures(out: Output, s: Settings, trials: List[Trial]):
    from .closed_loop import draw_scene
    from semsafe_ros.sim.scenes import make_scene
    plt = pyplot()
    shown = [k for k in s.kinds if any(t.kind == k for t in trials)]
    if not shown:
        return
    fig, axes = plt.subplots(len(shown), len(s.methods), figsize=(4.6 * len(s.methods),
                                                                   3.8 * len(shown)),
                             squeeze=False)
    for r, kind in enumerate(shown):
        scene = make_scene(kind, s.seed)
        for c, m in enumerate(s.methods):
            ax = axes[r, c]
            draw_scene(ax, scene, alpha=0.45)
            tr = next((t for t in trials if t.kind == kind and t.seed == s.seed
                       and t.method == m), None)
            if tr is None:
                ax.axis('off')
                continue
            p = tr.pose
            ax.plot(p[:, 0], p[:, 1], color='tab:blue', lw=1.2, zorder=3)
            relaxed = tr.delta > 1e-6
            binding = tr.binding & ~relaxed
            ax.scatter(p[1:][binding, 0], p[1:][binding, 1], s=5, color='gold', zorder=4,
                       label='perception row binding')
            ax.scatter(p[1:][relaxed, 0], p[1:][relaxed, 1], s=5, color='tab:red', zorder=4,
                       label='relaxed (slack > 0)')
            ax.plot(*scene.start[:2], 'ko', ms=4)
            ax.plot(*scene.goal[:2], 'k*', ms=8)
            sm = tr.summary
            gt = f'{sm["goal_time"]:.1f} s' if math.isfinite(sm['goal_time']) else 'not reached'
            ax.set_title(f'{kind} {s.seed}, {m}: {gt}, {sm["mean_speed"]:.2f} m/s', fontsize=8)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc='lower center', ncol=max(1, len(labels)), fontsize=7,
               frameon=False)
    fig.subplots_adjust(bottom=0.12 / len(shown))
    out.figure(fig, 'active_perception_trajectories')
    fig, axes = plt.subplots(len(shown), 2, figsize=(10, 2.8 * len(shown)), squeeze=False)
    for r, kind in enumerate(shown):
        for m in s.methods:
            tr = next((t for t in trials if t.kind == kind and t.seed == s.seed
                       and t.method == m), None)
            if tr is None:
                continue
            axes[r, 0].plot(tr.t[1:], tr.u[:, 0], lw=0.8, label=m)
            axes[r, 1].plot(tr.t[1:], tr.h_s, lw=0.8, label=m)
        axes[r, 0].set_ylabel(f'{kind}: v [m/s]')
        axes[r, 1].set_ylabel('h_s')
        axes[r, 1].axhline(0, color='k', lw=0.5)
    axes[0, 0].legend(fontsize=7)
    axes[-1, 0].set_xlabel('t [s]')
    axes[-1, 1].set_xlabel('t [s]')
    out.figure(fig, 'active_perception_signals')
    goal_time_figure(out, s, [t.summary for t in trials])


def goal_time_figure(out: Output, s: Settings, results):
    """Each scene's goal time per method over safety-only's, with the known-map bound as the
    floor no perception method can go below (``results``: the per-trial summaries); a run that
    did not reach the goal is drawn at the top edge."""
    by = {(r['kind'], r['seed'], r['method']): r for r in results}
    scenes = sorted({(r['kind'], r['seed']) for r in results})
    if not scenes or not any(k[2] == 'safety-only' for k in by):
        return
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(max(6.0, 0.45 * len(scenes)), 3.4))
    top = 1.6
    x = np.arange(len(scenes))
    style = {'ours': ('o', 'tab:blue'), 'caap': ('s', 'tab:orange'),
             KNOWN_MAP: ('_', 'k')}
    for m in [m for m in s.methods if m != 'safety-only']:
        ratio = []
        for kind, seed in scenes:
            a, ref = by.get((kind, seed, m)), by.get((kind, seed, 'safety-only'))
            if a is None or ref is None or not ref['reached']:
                ratio.append(math.nan)
            else:
                ratio.append(a['goal_time'] / ref['goal_time'] if a['reached'] else top)
        marker, color = style.get(m, ('x', 'tab:gray'))
        ax.plot(x, np.minimum(ratio, top), marker, color=color, ms=11 if m == KNOWN_MAP else 5,
                mew=2 if m == KNOWN_MAP else 1, ls='none', label=m)
    ax.axhline(1.0, color='tab:gray', lw=0.8, label='safety-only')
    ax.axhline(0.7, color='tab:red', lw=0.8, ls='--', label='target (0.7)')
    ax.set_xticks(x, [f'{k[0]}{k[1]}' for k in scenes], rotation=60, fontsize=7)
    ax.set_ylim(0.3, top + 0.05)
    ax.set_ylabel('goal time / safety-only')
    ax.set_title('per scene (not reached: drawn at the top; none where safety-only stalled); '
                 'known-map: the map known from the start, no perception method goes below it',
                 fontsize=7)
    ax.legend(fontsize=7, ncol=5, loc='lower left')
    out.figure(fig, 'active_perception_goal_times')


def main(trials=None, seed=0, out_dir='results/active-perception', quick=False, progress=print,
         **kw):
    s = Settings.quick(**kw) if quick else Settings(**kw)
    s.seed = seed
    if trials is not None:
        if trials <= 0:
            raise ValueError(f'{NAME}: trials must be positive')
        s.seeds = int(trials)
    return run(s, out_dir, progress)
