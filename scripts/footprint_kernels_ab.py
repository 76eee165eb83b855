#!/usr/bin/env python3
"""Each compiled footprint kernel against another version of the kernel module, on the same
inputs, alternately in one process (a shared machine's load hits both alike).

The inputs are those of one real cold evaluation of I and its pose gradient (the scene and
the masked set of `semsafe bench perception`), recorded as the kernels are called. The other
version is a footprint_kernels.py from an export of an older commit, e.g.

    git archive 73f5406 | tar -x -C /tmp/old
    .venv/bin/python scripts/footprint_kernels_ab.py --old /tmp/old/semsafe_ros/render/footprint_kernels.py

Prints, per kernel, the median ms of each version and the median of the paired ratios
(new / old). docs/perception.md, "Cheaper erf", quotes it.
"""
import argparse
import dataclasses
import importlib.util
import sys
import time

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--old', required=True, help="the other version's footprint_kernels.py")
    ap.add_argument('--threads', type=int, default=1, help='kernel threads (default 1)')
    ap.add_argument('--scenes', default='plant', help='plant or room (default plant)')
    ap.add_argument('--masked', type=int, default=20000, help='masked-set size (default 20000)')
    ap.add_argument('--resolution', default='80x60')
    ap.add_argument('--rounds', type=int, default=21)
    ap.add_argument('--hidden-tau', type=float, default=None,
                    help='FootprintParams.hidden_tau of the recorded evaluation (default: its '
                         'default; inf keeps every sample)')
    args = ap.parse_args()

    import torch

    from semsafe_ros.bench import perception as bench
    from semsafe_ros.cli import parse_size
    from semsafe_ros.perception import MaskParams, PerceptionParams, PerceptionUtility
    from semsafe_ros.render import footprint, footprint_kernels as new
    torch.set_num_threads(args.threads)
    spec = importlib.util.spec_from_file_location('semsafe_ros.render._footprint_kernels_old',
                                                  args.old)
    old = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = old
    spec.loader.exec_module(old)

    name, gmap, pose = bench._scenes(argparse.Namespace(scenes=args.scenes, map=None,
                                                        room_size=300000))[0]
    r, _ = bench._radius_for(gmap, pose, args.masked)
    w, h = parse_size(args.resolution, '--resolution')
    util = PerceptionUtility(gmap, params=PerceptionParams(
        mask=MaskParams(r_min=r, beta_1=0.0, spacing=min(0.5 * r, 0.15)), resolution=(w, h),
        model='footprint', gradient='autograd'))
    fm = util.footprint_model()
    if args.hidden_tau is not None:
        fm.params = dataclasses.replace(fm.params, hidden_tau=args.hidden_tau)
    recorded = {}
    run = footprint._run

    def record(kernel, *a):
        recorded[kernel] = a
        return run(kernel, *a)
    footprint._run = record
    try:
        fm.clear_reuse()
        v = util.evaluate(pose, gradient=True)
    finally:
        footprint._run = run
    print(f'{name}: {v.masked} masked, {v.rendered} rendered, {w}x{h}, {args.threads} '
          f'thread(s); kernels: {", ".join(recorded)}')
    # the occlusion factors' samples behind more than hidden_tau of T^2's optical depth
    vol, _, compact, lz0, scale, B, npix, zi, _, rows, alpha = recorded['occlusion_factors'][:11]
    b = np.clip(np.floor((np.log(zi) - lz0) * scale), 0, B - 1).astype(np.int64)
    lam2 = vol[np.maximum(compact[rows], 0) + (b * npix)[:, None], 0][alpha > 0]
    print(f'  occlusion-factor samples with lam2 > {fm.params.hidden_tau:g}: '
          f'{np.mean(lam2 > fm.params.hidden_tau):.0%} of {lam2.size}')
    suffix = '_par' if args.threads > 1 else ''
    for kernel, a in recorded.items():
        a = [args.threads if x is footprint._THREADS else x for x in a]
        # (a kernel that had no parallel variant then: its serial one)
        f_old = getattr(old, kernel + suffix, getattr(old, kernel))
        f_new = getattr(new, kernel + suffix)
        # an older kernel without the newer trailing arguments (hidden_tau) gets the rest
        n_old = f_old.py_func.__code__.co_argcount

        # the occlusion factors before 2026-12-21 read the samples as (9, n), now (n, 9)
        transpose = (kernel == 'occlusion_factors'
                     and '(n, 9)' not in (f_old.py_func.__doc__ or ''))

        a_old = list(a)
        if (f_new.py_func.__code__.co_varnames[:2] == ('X', 'ids')
                and f_old.py_func.__code__.co_varnames[0] == 'P'):   # before: the rows X[ids]
            a_old = [np.ascontiguousarray(a[0][a[1]])] + a_old[2:]
        a_old = a_old[:n_old]
        if transpose:   # rows, alpha, d2, laid out for the old kernel before timing
            for j in (9, 10, 11):
                a_old[j] = np.ascontiguousarray(a_old[j].T)

        def timed(f):
            b = list(a) if f is f_new else list(a_old)
            if kernel == 'point_scatter':   # it adds into its first argument
                b[0] = np.zeros_like(a[0])
            t0 = time.perf_counter()
            f(*b)
            return time.perf_counter() - t0
        with new.threads(args.threads), old.threads(args.threads):
            timed(f_old), timed(f_new)   # compile / load from the cache
            t_old, t_new = [], []
            for _ in range(args.rounds):
                t_old.append(timed(f_old))
                t_new.append(timed(f_new))
        t_old, t_new = 1e3 * np.array(t_old), 1e3 * np.array(t_new)
        print(f'  {kernel:18s} old {np.median(t_old):7.2f} ms  new {np.median(t_new):7.2f} ms  '
              f'new/old {np.median(t_new / t_old):.3f}', flush=True)


if __name__ == '__main__':
    main()
