"""`ackermann` (paper Fig. 4-5, in simulation): the Ackermann model with the higher-order barrier.

The car model of the control core (kinematic bicycle, acceleration and
steering inputs, bounded braking), the exponential HOCBF safety row, A* +
pure pursuit (with reversing for sharp turns) as the nominal controller, and
the simulator's actuator (steering servo, optional delay) fed through the same
``AckermannDrive`` encoding the controller node sends. Reported: goal time,
path length, minimum h_s (the paper's real-robot run: 0.046 m over 38 s),
ground-truth clearance of the car's footprint; figures: the trajectory over
the scene with the h_s = 0 contour at the robot's height, and h_s, speed and
steering angle over time.

The perception row is not in this run (the online information utility costs
seconds per executed view on this 2-core machine); h_p is therefore not
plotted.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .closed_loop import LoopParams, controller_map, draw_scene, run_loop
from .common import Output, markdown_table, pyplot

NAME = 'ackermann'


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
    seed: int = 0
    workers: int = 1
    cli: str = ''

    @classmethod
    def quick(cls, **kw):
        base = dict(scenes=('room:1',), steps=600, contour_resolution=0.2)
        base.update(kw)
        return cls(**base)


def run(s: Settings, out_dir, progress=print) -> dict:
    from semsafe_ros.safety.barrier import BarrierParams, SafetyBarrier
    from semsafe_ros.sim.scenes import make_scene
    out = Output(out_dir, NAME)
    rows, results, runs = [], [], []
    for spec in s.scenes:
        kind, _, seed = spec.partition(':')
        scene = make_scene(kind, int(seed or 0) + s.seed)
        lp = LoopParams(dynamics='ackermann', dt=s.dt, steps=s.steps, epsilon=s.epsilon,
                        margin=s.margin, robot_radius=s.robot_radius, v_des=s.v_des,
                        actuator_delay=s.actuator_delay, seed=s.seed)
        r = run_loop(scene, lp)
        sm = dict(r.summary, scene=f'{scene.kind} {scene.seed}')
        results.append(sm)
        rows.append([sm['scene'], 'yes' if r.reached else 'no', sm['goal_time'],
                     sm['path_length'], sm['mean_speed'], sm['min_h_s'], sm['mean_h_s'],
                     sm['min_clearance'], 'yes' if r.collided else 'no', sm['qp_failures']])
        progress(f'{NAME}: {spec}: reached={r.reached} min h_s={sm["min_h_s"]:.3f}')
        # h_s on a grid at the robot's height, for the zero contour.
        barrier = SafetyBarrier(controller_map(scene), BarrierParams(
            epsilon=s.epsilon, robot_radius=s.robot_radius, margin=s.margin))
        lo, hi = scene.bounds
        xs = np.arange(lo[0], hi[0] + 1e-9, s.contour_resolution)
        ys = np.arange(lo[1], hi[1] + 1e-9, s.contour_resolution)
        X, Y = np.meshgrid(xs, ys)
        P = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, lp.height)])
        H = barrier.evaluate_batch(P)['bound_low'].reshape(X.shape)
        runs.append((scene, r, (X, Y, H)))
    table = markdown_table(['scene', 'reached', 'goal time [s]', 'path length [m]',
                            'mean speed [m/s]', 'min h_s', 'mean h_s', 'min clearance [m]',
                            'collision', 'QP fallbacks'], rows)
    _figures(out, runs)
    notes = ('Kinematic bicycle (wheelbase 0.33 m, |steer| <= 0.45 rad, a in [-2, 1] m/s^2, '
             f'v <= 1 m/s), HOCBF gains k1 = k2 = 2, actuator delay {s.actuator_delay} s, '
             'steering servo 3 rad/s; ground truth: the car footprint (a row of balls) '
             'against the meshes. min clearance is the ground-truth distance of the '
             'footprint to the nearest obstacle.')
    settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(s).items()}
    return out.finish('Ackermann model with the higher-order barrier (paper Fig. 4-5, simulated)',
                      settings, table, results, notes)


def _figures(out: Output, runs):
    plt = pyplot()
    n = len(runs)
    fig, axes = plt.subplots(1, n, figsize=(5.5 * n, 4.3), squeeze=False)
    for ax, (scene, r, (X, Y, H)) in zip(axes[0], runs):
        draw_scene(ax, scene, alpha=0.5)
        ax.contour(X, Y, H, levels=[0.0], colors='tab:blue', linewidths=0.8)
        sc = ax.scatter(r.pose[1:, 0], r.pose[1:, 1], c=r.h_s, s=3, cmap='viridis')
        ax.plot(r.plan[:, 0], r.plan[:, 1], 'k--', lw=0.6)
        fig.colorbar(sc, ax=ax, label='h_s', shrink=0.7)
        ax.set_title(f'{scene.kind} {scene.seed}: executed path (colour h_s), h_s = 0 (blue)',
                     fontsize=8)
    out.figure(fig, 'ackermann_trajectories')
    fig, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    for scene, r, _ in runs:
        lab = f'{scene.kind} {scene.seed}'
        t = r.t[1:]
        axes[0].plot(t, r.h_s, label=lab)
        v = np.r_[0.0, np.linalg.norm(np.diff(r.pose[:, :2], axis=0), axis=1)] / np.r_[1.0, np.diff(r.t)]
        axes[1].plot(r.t, v, label=lab)
        axes[2].plot(t, np.degrees(np.arctan(r.u[:, 1])), label=lab)
    axes[0].axhline(0, color='k', lw=0.5)
    axes[0].set_ylabel('h_s')
    axes[1].set_ylabel('speed [m/s]')
    axes[2].set_ylabel('steering [deg]')
    axes[2].set_xlabel('t [s]')
    axes[0].legend(fontsize=7)
    out.figure(fig, 'ackermann_signals')


def main(trials=None, seed=0, out_dir='results/ackermann', quick=False, progress=print, **kw):
    s = Settings.quick(**kw) if quick else Settings(**kw)
    s.seed = seed
    if trials is not None:
        if trials <= 0:
            raise ValueError('ackermann: trials must be positive')
        s.scenes = tuple(s.scenes[:trials]) if trials <= len(s.scenes) else s.scenes
    if math.isnan(s.dt) or s.dt <= 0:
        raise ValueError('ackermann: dt must be positive')
    return run(s, out_dir, progress)
