"""`semantic` (paper Fig. 3): geometry-only safety against semantic kappa.

The same controller (A* + pure pursuit + composite barrier + CBF-QP, unicycle)
in procedural indoor scenes with hazardous classes (people, glass, stairs),
once with kappa = 1 for every Gaussian and once with the class table's kappa.
Reported per scene: path length, goal time, mean and minimum h_s, ground-truth
minimum clearance and the minimum distance to each class; a trajectory figure.

The active-perception row is not part of this run (the scenes are fully
known), so the comparison isolates what the semantic weights change.
Note that with ``rho_i = kappa_i (AV@R_i - r)`` kappa does not move a single
obstacle's zero level set; it changes which obstacle dominates the soft-min
(and so the barrier's gradient) where several are near, which is where the
trajectories can differ.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .closed_loop import LoopParams, draw_scene, run_loop
from .common import Output, markdown_table, pyplot

NAME = 'semantic'
HAZARDS = ('person', 'glass', 'stairs')


@dataclass
class Settings:
    kinds: Sequence[str] = ('room', 'corridor', 'office')
    seeds: int = 3                  # scenes per kind: seeds seed .. seed + seeds - 1
    steps: int = 1500
    dt: float = 0.05
    epsilon: float = 0.1
    margin: float = 0.1
    robot_radius: float = 0.2
    v_des: float = 0.5
    seed: int = 0
    workers: int = 1
    cli: str = ''

    @classmethod
    def quick(cls, **kw):
        base = dict(kinds=('room',), seeds=1, steps=600)
        base.update(kw)
        return cls(**base)


def run(s: Settings, out_dir, progress=print) -> dict:
    from semsafe_ros.sim.scenes import make_scene
    out = Output(out_dir, NAME)
    rows, results, runs = [], [], []
    for kind in s.kinds:
        for seed in range(s.seed, s.seed + s.seeds):
            scene = make_scene(kind, seed)
            pair = {}
            for semantic in (False, True):
                lp = LoopParams(dynamics='unicycle', dt=s.dt, steps=s.steps, epsilon=s.epsilon,
                                margin=s.margin, robot_radius=s.robot_radius, v_des=s.v_des,
                                semantic=semantic, seed=seed)
                r = run_loop(scene, lp)
                label = 'semantic' if semantic else 'geometric'
                pair[label] = r
                sm = dict(r.summary, kind=kind, seed=seed, method=label)
                results.append(sm)
                dist = sm['min_distance_by_class']
                rows.append([f'{kind} {seed}', label, 'yes' if r.reached else 'no',
                             sm['goal_time'], sm['path_length'], sm['mean_h_s'], sm['min_h_s'],
                             sm['min_clearance'], 'yes' if r.collided else 'no']
                            + [dist.get(c, float('nan')) for c in HAZARDS])
                progress(f'{NAME}: {kind} seed {seed} {label}: reached={r.reached} '
                         f'time={sm["goal_time"]:.1f} s')
            runs.append((scene, pair))
    table = markdown_table(['scene', 'safety', 'reached', 'goal time [s]', 'path length [m]',
                            'mean h_s', 'min h_s', 'min clearance [m]', 'collision']
                           + [f'min dist {c} [m]' for c in HAZARDS], rows)
    _figure(out, runs)
    notes = ('Unicycle, A* + pure pursuit nominal, composite barrier (c = '
             f'{1 - s.epsilon:.2f}, margin {s.margin}) + CBF-QP; the map is the scene\'s '
             'ground-truth splat without the floor. h_s values are not comparable between the '
             'two rows of a scene (kappa scales rho); distances are ground truth from the meshes.')
    settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(s).items()}
    return out.finish('Semantic risk weights against geometry-only safety (paper Fig. 3)',
                      settings, table, results, notes)


def _figure(out: Output, runs):
    plt = pyplot()
    n = len(runs)
    cols = min(3, n)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 4.2 * rows), squeeze=False)
    for ax, (scene, pair) in zip(axes.ravel(), runs):
        draw_scene(ax, scene, alpha=0.6)
        for label, col in (('geometric', 'tab:blue'), ('semantic', 'tab:green')):
            r = pair[label]
            ax.plot(r.pose[:, 0], r.pose[:, 1], color=col, lw=1.5, label=label)
        ax.plot(*scene.start[:2], 'ko', ms=4)
        ax.plot(*scene.goal[:2], 'k*', ms=8)
        ax.set_title(f'{scene.kind} seed {scene.seed}')
        ax.legend(fontsize=6, loc='upper left', ncol=2)
    for ax in axes.ravel()[n:]:
        ax.axis('off')
    out.figure(fig, 'semantic_trajectories')


def main(trials=None, seed=0, out_dir='results/semantic', quick=False, progress=print, **kw):
    s = Settings.quick(**kw) if quick else Settings(**kw)
    s.seed = seed
    if trials is not None:
        if trials <= 0:
            raise ValueError('semantic: trials must be positive')
        s.seeds = int(trials)
    return run(s, out_dir, progress)
