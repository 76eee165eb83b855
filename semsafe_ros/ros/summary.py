"""Summary of a recorded run of the node graph (the MCAP that scripts/replay.sh writes).

Decodes the graph's outputs from the bag and reports what an operator checks
first: did the map grow, did labels arrive, how often and how fast were
barrier states and commands produced, did the QP keep the safety row, how
often did the controller stop, and the last diagnostics of every node.
"""
from __future__ import annotations

import math
from typing import Dict

import numpy as np

from .bag import bag_info, iter_bag

TOPICS = {
    'map': '/map/gaussians', 'labelled': '/map/labelled', 'barrier': '/barrier_state',
    'qp': '/cbf_qp/state', 'drive': '/drive', 'twist': '/cmd_vel', 'plan': '/plan',
    'diagnostics': '/diagnostics', 'odom': '/odom', 'markers': '/barrier_markers',
}


def _rate(times_ns) -> float:
    t = np.sort(np.asarray(times_ns, dtype=np.float64)) * 1e-9
    if len(t) < 2 or t[-1] <= t[0]:
        return 0.0
    return (len(t) - 1) / (t[-1] - t[0])


def _stats(v) -> Dict[str, float]:
    a = np.asarray(v, dtype=float)
    a = a[np.isfinite(a)]
    if not len(a):
        return {}
    return {'min': float(a.min()), 'median': float(np.median(a)),
            'p99': float(np.percentile(a, 99)), 'max': float(a.max())}


def summarize(path) -> dict:
    from rclpy.serialization import deserialize_message

    from . import convert as cv
    info = bag_info(path)
    out = {'bag': str(path), 'duration_s': round(info.duration_s, 3),
           'topics': {t: i.count for t, i in sorted(info.topics.items())}}
    present = set(info.topics)
    cls = {t: cv.message_class(info.topics[t].msgtype) for t in present}

    sizes, labelled, kappa_ok = [], [], True
    barrier_t, h_s, eval_ms, p_active, bad_states = [], [], [], [], 0
    qp = {k: [] for k in ('ok', 'fallback', 'stop', 'safety_margin', 'delta', 'h_s_corrected',
                          'step_ms', 'speed_cmd')}
    qp_t, cmd_t, plan_n, diags = [], [], 0, {}
    for m in iter_bag(path):
        if m.topic in (TOPICS['map'], TOPICS['labelled']):
            msg = deserialize_message(m.data, cls[m.topic])
            names = {f.name for f in msg.fields}
            n = int(msg.width) * int(msg.height)
            if m.topic == TOPICS['map']:
                sizes.append(n)
            else:
                labelled.append(n)
                kappa_ok &= {'class_id', 'confidence', 'kappa'} <= names
        elif m.topic == TOPICS['barrier']:
            msg = deserialize_message(m.data, cls[m.topic])
            try:
                s = cv.msg_to_barrier_state(msg)
            except ValueError:
                bad_states += 1
                continue
            barrier_t.append(m.log_time_ns)
            h_s.append(s.h_s)
            eval_ms.append(s.eval_ms)
            p_active.append(1.0 if s.perception_active else 0.0)
        elif m.topic == TOPICS['qp']:
            msg = deserialize_message(m.data, cls[m.topic])
            d = dict(zip(msg.name, msg.position))
            qp_t.append(m.log_time_ns)
            for k in qp:
                qp[k].append(d.get(k, math.nan))
        elif m.topic in (TOPICS['drive'], TOPICS['twist']):
            cmd_t.append(m.log_time_ns)
        elif m.topic == TOPICS['plan']:
            plan_n += 1
        elif m.topic == TOPICS['diagnostics']:
            msg = deserialize_message(m.data, cls[m.topic])
            for st in msg.status:
                diags[st.name] = {'level': int.from_bytes(st.level, 'little')
                                  if isinstance(st.level, bytes) else int(st.level),
                                  'message': st.message,
                                  'values': {kv.key: kv.value for kv in st.values}}
    out['map'] = {'messages': len(sizes), 'gaussians_first': sizes[0] if sizes else 0,
                  'gaussians_last': sizes[-1] if sizes else 0,
                  'grew': bool(len(sizes) >= 2 and sizes[-1] > sizes[0])}
    out['labelled_map'] = {'messages': len(labelled), 'fields_present': bool(labelled)
                           and kappa_ok, 'gaussians_last': labelled[-1] if labelled else 0}
    out['barrier_state'] = {'messages': len(barrier_t), 'rejected': bad_states,
                            'rate_hz': round(_rate(barrier_t), 2), 'h_s': _stats(h_s),
                            'eval_ms': _stats(eval_ms),
                            'perception_active_fraction': float(np.mean(p_active))
                            if p_active else 0.0}
    ok = np.asarray(qp['ok'], float)
    stop = np.asarray(qp['stop'], float)
    live = stop < 0.5
    margin = np.asarray(qp['safety_margin'], float)[live & (ok > 0.5)]
    out['commands'] = {'messages': len(cmd_t), 'rate_hz': round(_rate(cmd_t), 2),
                       'stops': int((stop > 0.5).sum()),
                       'qp_solved': int((ok > 0.5).sum()),
                       'qp_fallbacks': int(((ok < 0.5) & live).sum()),
                       'min_safety_margin': float(margin.min()) if len(margin) else None,
                       'delta_max': float(np.nanmax(qp['delta'])) if qp['delta'] else None,
                       'speed_cmd': _stats(qp['speed_cmd']),
                       'step_ms': _stats(np.asarray(qp['step_ms'])[live])}
    out['plan_messages'] = plan_n
    out['diagnostics'] = {k: {'level': v['level'], 'message': v['message']}
                          for k, v in sorted(diags.items())}
    return out


def format_summary(s: dict) -> str:
    b, c, mp = s['barrier_state'], s['commands'], s['map']
    lines = [
        f"run {s['bag']} ({s['duration_s']} s recorded)",
        f"map: {mp['messages']} messages, {mp['gaussians_first']} -> {mp['gaussians_last']} "
        f"Gaussians ({'grew' if mp['grew'] else 'did not grow'})",
        f"labelled map: {s['labelled_map']['messages']} messages, class_id/confidence/kappa "
        f"{'present' if s['labelled_map']['fields_present'] else 'MISSING'}",
        f"barrier states: {b['messages']} at {b['rate_hz']} Hz, h_s "
        f"{b['h_s'].get('min', float('nan')):.3f}..{b['h_s'].get('max', float('nan')):.3f}, "
        f"eval median {b['eval_ms'].get('median', float('nan')):.2f} ms",
        f"commands: {c['messages']} at {c['rate_hz']} Hz; QP solved {c['qp_solved']}, "
        f"fallbacks {c['qp_fallbacks']}, stops {c['stops']}, min safety margin "
        + (f"{c['min_safety_margin']:.3f}" if isinstance(c['min_safety_margin'], (int, float))
           else f"{c['min_safety_margin']}"),
        f"plan messages: {s['plan_messages']}",
    ]
    for name, d in s['diagnostics'].items():
        lines.append(f"  {name}: level {d['level']} {d['message']}")
    return '\n'.join(lines)
