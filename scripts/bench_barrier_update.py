#!/usr/bin/env python3
"""barrier_node's map handling: a full SafetyBarrier build against the node's incremental
path (copy the old index, SafetyBarrier.update with the changed rows) for a map that grew.

    .venv/bin/python scripts/bench_barrier_update.py [--gaussians 500000] [--grow 0.02]
        [--changed 0.01] [--repeat 3]

The map is the real plant splat tiled along y; the next map appends --grow x N rows and
moves --changed x N existing ones (what a mapper publishing a growing map does).
"""
import argparse
import copy
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--gaussians', type=int, default=500000)
    ap.add_argument('--grow', type=float, default=0.02)
    ap.add_argument('--changed', type=float, default=0.01)
    ap.add_argument('--repeat', type=int, default=3)
    a = ap.parse_args(argv)
    from semsafe_ros.bench.barrier import default_splat
    from semsafe_ros.bench.common import machine
    from semsafe_ros.map.ply import read_ply
    from semsafe_ros.safety.barrier import changed_rows
    from semsafe_ros.ros.latency import tiled_plant
    from semsafe_ros.safety.barrier import BarrierParams, SafetyBarrier
    plant = read_ply(default_splat())
    big = tiled_plant(a.gaussians, base=plant, spacing=np.ptp(plant.means[:, 1]) + 0.1)
    big.kappa = np.ones(len(big))
    rng = np.random.default_rng(0)
    n_new, n_ch = int(a.grow * len(big)), int(a.changed * len(big))
    new = big.copy()
    moved = rng.choice(len(big), n_ch, replace=False)
    new.means[moved] += rng.normal(0, 0.01, (n_ch, 3))
    new.invalidate()
    extra = big.subset(rng.choice(len(big), n_new, replace=False)).copy()
    extra.means += np.array([0.0, 0.0, 0.3])
    new = new.concatenate(extra)
    params = BarrierParams()
    old = SafetyBarrier(big, params)
    build, upd, diff = [], [], []
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        SafetyBarrier(new, params)
        build.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ch = changed_rows(big, new)
        t1 = time.perf_counter()
        b = copy.deepcopy(old)
        b.update(new, changed=ch)
        upd.append(time.perf_counter() - t0)
        diff.append(t1 - t0)
    m = machine()
    print(f"{m['cpu']} ({m['cores']} cores, load {m['loadavg_1min']}), python {m['python']}; "
          f'{len(big)} -> {len(new)} Gaussians (+{n_new} new, {n_ch} changed)')
    print(f'full build      median {1e3 * np.median(build):.0f} ms')
    print(f'update (node)   median {1e3 * np.median(upd):.0f} ms '
          f'(changed_rows {1e3 * np.median(diff):.0f} ms, copy + update the rest)')


if __name__ == '__main__':
    main()
