"""Run active-perception trials one after another in this process and print each one's goal
time and final pose: the determinism check (the same trial twice, or after another trial),
and single trials at other settings (``--set KEY=VALUE``, as ``semsafe experiment``).

    python scripts/active_perception_repeat.py room:1:safety-only room:1:safety-only
    python scripts/active_perception_repeat.py room:0:ours room:1:safety-only
    python scripts/active_perception_repeat.py corridor:3:safety-only --set risk_check_margin=0.3
"""
import argparse

from semsafe_ros.experiments import active_perception as ap


def main(argv=None):
    from semsafe_ros.cli.experiment import parse_overrides
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('trials', nargs='+', metavar='KIND:SEED:METHOD')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE')
    a = p.parse_args(argv)
    s = ap.Settings(**parse_overrides(ap.Settings, a.set))
    for arg in a.trials:
        kind, seed, method = arg.split(':')
        tr = ap.run_trial(s, kind, int(seed), method)
        print(kind, seed, method, 'goal', tr.goal_time, 'steps', len(tr.t),
              'end', tr.pose[-1].round(6).tolist(),
              'fallbacks', tr.summary['plan_fallbacks'], 'replans', tr.replans, flush=True)


if __name__ == '__main__':
    main()
