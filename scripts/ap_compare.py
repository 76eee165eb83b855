#!/usr/bin/env python3
"""Per-run goal times of active-perception runs, side by side, and the headroom the
safety-only robot leaves.

Reads ``results.json`` of one or more run folders (a later folder's trial replaces an
earlier one's for the same scene and method, so an ours-only run can be set against another
run's baselines) and prints per scene: each method's goal time, ours / safety-only and
ours / CAAP, and safety-only's headroom: its path length / v_des (the time the same path
takes at the cruise speed, which no method can beat on that path) over its goal time, and,
where the run has the known-map reference, known-map / safety-only: the robot that needs no
information, the bound of what perception can buy. The last line gives the medians: a
method on safety-only's path can at best reach the median headroom ratio, and no perception
method the median known-map ratio; the issue's target (ours <= 0.7 x safety-only) needs
both <= 0.7. Where known-map is at least 5% faster than safety-only, "captured" is the share
of that gap ours closes: (safety-only - ours) / (safety-only - known-map), 1 = all of it
(-inf where ours did not reach the goal; the medians line counts the gaps ours reached).

    .venv/bin/python scripts/ap_compare.py runs/experiments/active-perception-norisk-yaw-yield
"""
import argparse
import json
import math
import pathlib

import numpy as np


def load(folders):
    by, v_des = {}, None
    for f in folders:
        d = json.loads((pathlib.Path(f) / 'results.json').read_text())
        v_des = d.get('settings', {}).get('v_des', v_des)
        for r in d['results']:
            by[(r['kind'], r['seed'], r['method'])] = r
    return by, (0.5 if v_des is None else float(v_des))


def ratio(a, b):
    return a / b if math.isfinite(a) and math.isfinite(b) else math.nan


def rows(by, v_des):
    """(kind, seed, {method: goal time}, ours/so, ours/caap, headroom, known/so, captured)
    per scene."""
    scenes = sorted({(k, s) for k, s, _ in by}, key=lambda ks: (ks[0], ks[1]))
    out = []
    for k, s in scenes:
        g = {m: by[(k, s, m)]['goal_time'] for m in ('ours', 'caap', 'safety-only', 'known-map')
             if (k, s, m) in by}
        so = by.get((k, s, 'safety-only'))
        head = (so['path_length'] / v_des / so['goal_time'] if so and so['reached']
                else math.nan)
        r_km = ratio(g.get('known-map', math.nan), g.get('safety-only', math.nan))
        gap = g.get('safety-only', math.nan) - g.get('known-map', math.nan)
        captured = ((g['safety-only'] - g.get('ours', math.nan)) / gap
                    if math.isfinite(gap) and r_km <= 0.95 else math.nan)
        out.append((k, s, g, ratio(g.get('ours', math.nan), g.get('safety-only', math.nan)),
                    ratio(g.get('ours', math.nan), g.get('caap', math.nan)), head, r_km,
                    captured))
    return out


def median(x):
    x = [v for v in x if math.isfinite(v)]
    return (float(np.median(x)), len(x)) if x else (math.nan, 0)


def main():
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('folders', nargs='+')
    a = p.parse_args()
    by, v_des = load(a.folders)
    fmt = lambda v: '   X' if not math.isfinite(v) else f'{v:5.1f}'   # noqa: E731
    print('scene        ours  caap  s-o known | ours/s-o ours/caap | s-o headroom known/s-o '
          'captured')
    rs = rows(by, v_des)
    for k, s, g, r_so, r_c, head, r_km, cap in rs:
        print(f'{k:8s} {s} {fmt(g.get("ours", math.nan))} {fmt(g.get("caap", math.nan))} '
              f'{fmt(g.get("safety-only", math.nan))} {fmt(g.get("known-map", math.nan))} |'
              f'    {r_so:5.2f}     {r_c:5.2f} |  {head:5.2f}      {r_km:5.2f}  '
              + ('' if math.isnan(cap) else f'{cap:6.2f}'))
    (mso, nso), (mc, nc), (mh, nh), (mk, nk) = (median([r[i] for r in rs]) for i in (3, 4, 5, 6))
    low = min((r[5] for r in rs if math.isfinite(r[5])), default=math.nan)
    caps = [r[7] for r in rs if math.isfinite(r[7])]
    print(f'medians: ours/safety-only {mso:.2f} ({nso} runs both reached), ours/CAAP {mc:.2f} '
          f'({nc}), safety-only headroom {mh:.2f} ({nh}; min {low:.2f}), known-map/safety-only '
          f'{mk:.2f} ({nk})' + (f'; ours captured {sum(c >= 0.5 for c in caps)} of the '
                                f'{len(caps)} gaps >= 5% it reached by half or more' if caps else ''))


if __name__ == '__main__':
    main()
