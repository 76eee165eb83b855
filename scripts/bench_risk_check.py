#!/usr/bin/env python3
"""The A* grid's barrier check (RiskGrid check, active-perception ``risk_check=barrier``):
SafetyBarrier.clear_at against min_rho >= threshold on the cells of the risk band.

    .venv/bin/python scripts/bench_risk_check.py [--kind office] [--seed 0] [--repeat 5]

The map is the experiment's partial prior of that scene (its obstacles, no view fused), the
grid and barrier those of ``semsafe experiment active-perception``; prints the band's size,
the median time of each over --repeat calls, and whether they agree cell for cell.
"""
import argparse
import time

import numpy as np


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--kind', default='office')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--repeat', type=int, default=5)
    a = p.parse_args(argv)
    from semsafe_ros.bench.common import machine
    from semsafe_ros.experiments import active_perception as ap
    from semsafe_ros.sim.scenes import make_scene
    s = ap.Settings()
    scene = make_scene(a.kind, a.seed)
    maps = ap._Maps(s, (scene.bounds[0], scene.bounds[1]))
    maps.update(ap.start_map(scene, s, 'safety-only', a.seed)[0])
    ij = np.argwhere(maps.grid.risk_band())
    P = np.column_stack([maps.grid.center_of(ij), np.full(len(ij), s.height)])
    times = {'min_rho': [], 'clear_at': []}
    for _ in range(a.repeat):
        t = time.perf_counter()
        ref = maps.barrier.min_rho(P) >= s.risk_check_margin
        times['min_rho'].append(time.perf_counter() - t)
        t = time.perf_counter()
        got = maps.barrier.clear_at(P, s.risk_check_margin)
        times['clear_at'].append(time.perf_counter() - t)
    m = machine()
    print(f'{a.kind} {a.seed}: {len(maps.gmap)} obstacle Gaussians, {len(P)} risk-band cells, '
          f'{int(got.sum())} clear at min rho >= {s.risk_check_margin} m; agree: '
          f'{bool(np.array_equal(ref, got))}')
    for k, v in times.items():
        print(f'  {k:9s} median {np.median(v) * 1e3:7.1f} ms over {a.repeat}')
    print(f'machine: {m["cores"]} cores, {m["cpu"]}, load {m["loadavg_1min"]}')


if __name__ == '__main__':
    main()
