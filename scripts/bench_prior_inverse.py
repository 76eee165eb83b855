#!/usr/bin/env python3
"""(H_i + reg I)^-1 for N Gaussians: `regularised_inverse` (vectorised 3 x 3 Cholesky) against
numpy's batched `np.linalg.inv`, alternately, on random information of one to many views
(rank one to full, eight decades); prints the median ms of each and the largest difference
relative to the inverse's largest entry. docs/perception.md, "The prior's inverse", quotes it.

    .venv/bin/python scripts/bench_prior_inverse.py [--n 20000] [--reg 16] [--rounds 21]
"""
import argparse
import time

import numpy as np

from semsafe_ros.bench.common import machine
from semsafe_ros.map.gaussians import regularised_inverse


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--n', type=int, default=20000, help='Gaussians (default 20000)')
    ap.add_argument('--reg', type=float, default=16.0,
                    help='prior information 1/m^2 (default 16: a 0.25 m prior std)')
    ap.add_argument('--rounds', type=int, default=21)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    J = rng.normal(size=(args.n, 3, 3)) * 10.0 ** rng.uniform(-1, 3, (args.n, 1, 1))
    J[: args.n // 4, 1:] = 0.0                              # a quarter rank one
    H = np.einsum('nki,nkj->nij', J, J)
    A = H + args.reg * np.eye(3)
    t_ours, t_np = [], []
    for _ in range(args.rounds):
        t0 = time.perf_counter()
        ours = regularised_inverse(H, args.reg)
        t_ours.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ref = np.linalg.inv(A)
        t_np.append(time.perf_counter() - t0)
    err = (np.abs(ours - ref).max(axis=(1, 2)) / np.abs(ref).max(axis=(1, 2))).max()
    print(f'machine: {machine()}')
    print(f'n {args.n}, reg {args.reg}: regularised_inverse {1e3 * np.median(t_ours):.2f} ms, '
          f'np.linalg.inv {1e3 * np.median(t_np):.2f} ms (medians of {args.rounds}); '
          f'largest relative difference {err:.1e}')


if __name__ == '__main__':
    main()
