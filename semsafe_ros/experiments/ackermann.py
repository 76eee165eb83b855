"""`ackermann` (paper Fig. 4-5, in simulation): the Ackermann model with the higher-order barrier.

The car model of the control core (kinematic bicycle, acceleration and
steering inputs, bounded braking), the exponential HOCBF safety row, A* +
pure pursuit (with reversing for sharp turns) as the nominal controller, and
the simulator's actuator (steering servo, optional delay) fed through the same
``AckermannDrive`` encoding the controller node sends.

Two kinds of run per scene:

- ``online`` (the paper's real-robot setting; default ``ours`` and
  ``safety-only``): the car starts from the partial prior of the
  `active-perception` experiment, maps the scene online from its RGB-D camera
  and replans, with ours' trajectory-relevant perception row in the CBF-QP
  (:func:`semsafe_ros.experiments.active_perception.run_trial` with
  ``dynamics='ackermann'``; its settings there, the camera and the perception
  row every ``sensing_period`` s);
- ``known map`` (``known_map``): the ground-truth splat known from the start,
  safety row only (:func:`~semsafe_ros.experiments.closed_loop.run_loop`).

Reported: goal time, path length, minimum and mean h_s (the paper's
real-robot run: min 0.046 m over 38 s), mean h_p and the share of perception
periods with a row, the ground-truth clearance of the car's footprint.
Figures: ours' trajectory coloured by perception state (green h_p > 0, red
h_p <= 0, grey no perception row) over the scene with the h_s = 0 contour of
its last map at the robot's height (blue), the known-map run dashed; and h_s,
h_p, steering angle and speed over time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .closed_loop import LoopParams, controller_map, draw_scene, run_loop
from .common import Output, markdown_table, pyplot

NAME = 'ackermann'
KNOWN = 'known map'


@dataclass
class Settings:
    scenes: Sequence[str] = ('room:1', 'office:0', 'corridor:2')
    steps: int = 1600
    dt: float = 0.05
    epsilon: float = 0.1
    margin: float = 0.1
    robot_radius: float = 0.2
    v_des: float = 0.5
    actuator_delay: float = 0.05
    contour_resolution: float = 0.1
    # methods of the active-perception experiment run on the online map (empty: none)
    online: Sequence[str] = ('ours', 'safety-only')
    known_map: bool = True           # also the run on the ground-truth map, no perception
    sensing_period: float = 0.3      # [s] between camera frames and perception rows
    # [s] held at rest against the barrier this long, the car backs up (control.recovery;
    # 0: never, the runs before this setting)
    backup_hold: float = 2.0
    seed: int = 0
    workers: int = 1
    cli: str = ''

    def __post_init__(self):
        from .active_perception import METHODS
        bad = [m for m in self.online if m not in METHODS]
        if bad:
            raise ValueError(f'{NAME}: unknown online methods {bad}; choose from '
                             f'{", ".join(METHODS)}')
        if not self.known_map and not self.online:
            raise ValueError(f'{NAME}: nothing to run (known_map false and no online methods)')
        if not (self.steps > 0 and self.dt > 0 and self.sensing_period >= self.dt
                and self.actuator_delay >= 0 and self.contour_resolution > 0
                and self.backup_hold >= 0):
            raise ValueError(f'{NAME}: invalid settings {self}')

    @classmethod
    def quick(cls, **kw):
        base = dict(scenes=('room:1',), steps=600, contour_resolution=0.2)
        base.update(kw)
        return cls(**base)

    def online_settings(self):
        """The active-perception settings of the online runs: its defaults, with this
        experiment's car, period, barrier and limits."""
        from .active_perception import Settings as APSettings
        every = max(1, int(round(self.sensing_period / self.dt)))
        return APSettings(dynamics='ackermann', dt=self.dt, steps=self.steps,
                          actuator_delay=self.actuator_delay, v_des=self.v_des,
                          epsilon=self.epsilon, margin=self.margin,
                          robot_radius=self.robot_radius, camera_every=every,
                          perception_every=every, methods=tuple(self.online), seed=self.seed,
                          backup_hold=self.backup_hold)


def run(s: Settings, out_dir, progress=print) -> dict:
    from semsafe_ros.control.body import footprint_of
    from semsafe_ros.control.dynamics import Ackermann
    from semsafe_ros.safety.barrier import BarrierParams, SafetyBarrier
    from semsafe_ros.sim.scenes import make_scene
    from .active_perception import run_trial
    out = Output(out_dir, NAME)
    aps = s.online_settings() if s.online else None
    rows, results, runs = [], [], []
    for spec in s.scenes:
        kind, _, seed = spec.partition(':')
        seed = int(seed or 0) + s.seed
        scene = make_scene(kind, seed)
        name = f'{scene.kind} {scene.seed}'
        per = {}
        for method in s.online:
            tr = run_trial(aps, kind, seed, method, keep_barrier=True)
            sm = dict(tr.summary, scene=name, run=method)
            per[method] = (tr, sm)
        if s.known_map:
            lp = LoopParams(dynamics='ackermann', dt=s.dt, steps=s.steps, epsilon=s.epsilon,
                            margin=s.margin, robot_radius=s.robot_radius, v_des=s.v_des,
                            actuator_delay=s.actuator_delay, backup_hold=s.backup_hold,
                            seed=s.seed)
            r = run_loop(scene, lp)
            sm = dict(r.summary, scene=name, run=KNOWN, mean_h_p=math.nan, row_share=math.nan)
            per[KNOWN] = (r, sm)
        for method, (r, sm) in per.items():
            results.append(sm)
            rows.append([name, method, 'yes' if sm['reached'] else 'no', sm['goal_time'],
                         sm['path_length'], sm['mean_speed'], sm['min_h_s'], sm['mean_h_s'],
                         sm['mean_h_p'], sm['row_share'], sm['min_clearance'],
                         'yes' if sm['collided'] else 'no', sm['qp_failures']])
            progress(f'{NAME}: {spec} {method}: reached={sm["reached"]} '
                     f'time={sm["goal_time"]:.1f} s min h_s={sm["min_h_s"]:.3f} '
                     f'mean h_p={sm["mean_h_p"]:.3g}')
        # h_s = 0 at the robot's height: on ours' last map (else the first online run's),
        # or on the known map
        shown = next((m for m in ('ours',) + tuple(s.online) if m in per), KNOWN)
        barrier = (per[shown][0].barrier if shown != KNOWN else SafetyBarrier(
            controller_map(scene), BarrierParams(
                epsilon=s.epsilon, margin=s.margin,   # a ball of the car's body (control.body)
                robot_radius=footprint_of(Ackermann(), s.robot_radius).ball_radius)))
        lo, hi = scene.bounds
        xs = np.arange(lo[0], hi[0] + 1e-9, s.contour_resolution)
        ys = np.arange(lo[1], hi[1] + 1e-9, s.contour_resolution)
        X, Y = np.meshgrid(xs, ys)
        height = aps.height if aps is not None else LoopParams().height
        P = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, height)])
        H = barrier.evaluate_batch(P)['bound_low'].reshape(X.shape)
        runs.append((scene, shown, {m: r for m, (r, _) in per.items()}, (X, Y, H)))
    table = markdown_table(['scene', 'run', 'reached', 'goal time [s]', 'path length [m]',
                            'mean speed [m/s]', 'min h_s', 'mean h_s', 'mean h_p', 'row share',
                            'min clearance [m]', 'collision', 'QP fallbacks'], rows)
    _figures(out, runs)
    notes = ('Kinematic bicycle (wheelbase 0.33 m, |steer| <= 0.45 rad, a in [-2, 1] m/s^2, '
             f'v <= 1 m/s, cruise {s.v_des} m/s), HOCBF gains k1 = k2 = 2, actuator delay '
             f'{s.actuator_delay} s, steering servo 3 rad/s. Online runs: the partial prior, '
             'camera, mapper, A* replanner and perception row of the active-perception '
             f'experiment at its defaults, a frame and a perception row every '
             f'{s.sensing_period} s; "{KNOWN}": the ground-truth splat from the start, no '
             'perception row. h_s of the online runs is on the current map (its AV@R term '
             'grows with each Gaussian\'s position uncertainty), so it is not comparable '
             'with the known map\'s. Row share: perception periods whose evaluation gave a '
             'row. Ground truth: the car footprint (a row of balls) against the meshes; min '
             'clearance is its distance to the nearest obstacle.')
    settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(s).items()}
    return out.finish('Ackermann model with the higher-order barrier (paper Fig. 4-5, simulated)',
                      settings, table, results, notes)


def _perception_colours(h_p):
    """Per step: green where h_p > 0, red where h_p <= 0, grey where there was no row."""
    c = np.tile(np.array([0.6, 0.6, 0.6, 1.0]), (len(h_p), 1))
    has = np.isfinite(h_p)
    c[has & (h_p > 0)] = (0.1, 0.65, 0.2, 1.0)
    c[has & (h_p <= 0)] = (0.85, 0.1, 0.1, 1.0)
    return c


def _figures(out: Output, runs):
    from matplotlib.lines import Line2D
    plt = pyplot()
    n = len(runs)
    fig, axes = plt.subplots(1, n, figsize=(5.5 * n, 4.6), squeeze=False)
    for ax, (scene, shown, per, (X, Y, H)) in zip(axes[0], runs):
        draw_scene(ax, scene, alpha=0.5)
        ax.contour(X, Y, H, levels=[0.0], colors='tab:blue', linewidths=0.8)
        handles = [Line2D([], [], color='tab:blue', lw=0.8, label=f'h_s = 0 ({shown})')]
        if KNOWN in per:
            r = per[KNOWN]
            ax.plot(r.pose[:, 0], r.pose[:, 1], 'k--', lw=0.7)
            handles.append(Line2D([], [], color='k', ls='--', lw=0.7, label=KNOWN))
        for m, tr in per.items():
            if m == KNOWN:
                continue
            if m == 'ours':
                ax.scatter(tr.pose[1:, 0], tr.pose[1:, 1], c=_perception_colours(tr.h_p), s=4)
                handles += [Line2D([], [], color=c, marker='o', ls='', ms=4, label=lab)
                            for c, lab in (((0.1, 0.65, 0.2), 'ours, h_p > 0'),
                                           ((0.85, 0.1, 0.1), 'ours, h_p <= 0'),
                                           ((0.6, 0.6, 0.6), 'ours, no row'))]
            else:
                ax.plot(tr.pose[:, 0], tr.pose[:, 1], ':', color='tab:purple', lw=1.0)
                handles.append(Line2D([], [], color='tab:purple', ls=':', label=m))
        ax.legend(handles=handles, fontsize=6, loc='best')
        ax.set_title(f'{scene.kind} {scene.seed}: executed paths, perception state, h_s = 0',
                     fontsize=8)
    out.figure(fig, 'ackermann_trajectories')

    fig, axes = plt.subplots(4, 1, figsize=(7, 8), sharex=True)
    for i, (scene, _, per, _) in enumerate(runs):
        lab, col = f'{scene.kind} {scene.seed}', f'C{i}'
        main = per.get('ours') or next(iter(per.values()))
        kind = 'ours' if 'ours' in per else next(iter(per))
        t = main.t[1:]
        axes[0].plot(t, main.h_s, color=col, label=f'{lab} {kind}')
        if KNOWN in per and kind != KNOWN:
            axes[0].plot(per[KNOWN].t[1:], per[KNOWN].h_s, '--', color=col, lw=0.7,
                         label=f'{lab} {KNOWN}')
        if getattr(main, 'h_p', None) is not None:
            axes[1].plot(t, main.h_p, '.', color=col, ms=2, label=lab)
        axes[2].plot(t, np.degrees(np.arctan(main.u[:, 1])), color=col, label=lab)
        v = np.linalg.norm(np.diff(main.pose[:, :2], axis=0), axis=1) / np.maximum(
            np.diff(main.t), 1e-9)
        axes[3].plot(t, v, color=col, label=lab)
    for ax in axes[:2]:
        ax.axhline(0, color='k', lw=0.5)
    axes[0].set_ylabel('h_s')
    axes[1].set_ylabel('h_p (ours)')
    axes[2].set_ylabel('steering [deg]')
    axes[3].set_ylabel('speed [m/s]')
    axes[3].set_xlabel('t [s]')
    axes[0].legend(fontsize=6)
    out.figure(fig, 'ackermann_signals')


def main(trials=None, seed=0, out_dir='results/ackermann', quick=False, progress=print, **kw):
    s = Settings.quick(**kw) if quick else Settings(**kw)
    s.seed = seed
    if trials is not None:
        if trials <= 0:
            raise ValueError('ackermann: trials must be positive')
        s.scenes = tuple(s.scenes[:trials]) if trials <= len(s.scenes) else s.scenes
    return run(s, out_dir, progress)
