"""scripts/ap_compare.py: per-run ratios and safety-only's headroom."""
import json
import math

import pytest

from script_module import load_script


def _script():
    return load_script('ap_compare')


def _r(kind, seed, method, t, length=10.0):
    return {'kind': kind, 'seed': seed, 'method': method, 'goal_time': t,
            'reached': math.isfinite(t), 'path_length': length}


def _write(d, results, v_des=0.5):
    d.mkdir()
    (d / 'results.json').write_text(json.dumps({'settings': {'v_des': v_des},
                                                'results': results}))
    return d


def test_ratios_headroom_and_later_folders_replace_trials(tmp_path):
    m = _script()
    base = _write(tmp_path / 'base', [_r('room', 0, 'ours', 40.0), _r('room', 0, 'caap', 25.0),
                                      _r('room', 0, 'safety-only', 25.0),
                                      _r('room', 1, 'safety-only', 40.0, length=12.0),
                                      _r('room', 1, 'ours', math.inf)])
    new = _write(tmp_path / 'new', [_r('room', 0, 'ours', 20.0)])
    by, v_des = m.load([base, new])
    assert v_des == 0.5 and by[('room', 0, 'ours')]['goal_time'] == 20.0
    rows = {(k, s): rest for k, s, *rest in m.rows(by, v_des)}
    g, r_so, r_c, head, r_km, cap = rows[('room', 0)]
    assert r_so == pytest.approx(0.8) and r_c == pytest.approx(0.8)
    assert head == pytest.approx(10.0 / 0.5 / 25.0)      # 20 s at cruise speed of 25 s
    assert math.isnan(r_km) and math.isnan(cap)          # no known-map reference here
    g, r_so, r_c, head, r_km, cap = rows[('room', 1)]
    assert math.isnan(r_so) and math.isnan(r_c) and head == pytest.approx(0.6)
    assert m.median([0.8, math.nan, 0.6]) == (pytest.approx(0.7), 2)


def test_known_map_ratio_and_the_share_of_its_gap_ours_closes(tmp_path):
    m = _script()
    d = _write(tmp_path / 'km', [_r('room', 0, 'safety-only', 30.0), _r('room', 0, 'ours', 25.0),
                                 _r('room', 0, 'known-map', 20.0),
                                 _r('room', 1, 'safety-only', 20.0), _r('room', 1, 'ours', 21.0),
                                 _r('room', 1, 'known-map', 19.5)])
    rows = {(k, s): rest for k, s, *rest in m.rows(*m.load([d]))}
    *_, r_km, cap = rows[('room', 0)]
    assert r_km == pytest.approx(2 / 3) and cap == pytest.approx(0.5)   # 5 s of the 10 s gap
    *_, r_km, cap = rows[('room', 1)]
    assert r_km == pytest.approx(0.975) and math.isnan(cap)            # a gap under 5%: none
