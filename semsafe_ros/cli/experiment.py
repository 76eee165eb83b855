"""`semsafe experiment`: run one of the paper's experiments and write its table and figures."""


def add_parser(sub):
    p = sub.add_parser('experiment', help="reproduce one of the paper's experiments",
                       description='Run an experiment of the paper (section IV) in the '
                                   'in-process simulator against its baselines; writes table.md, '
                                   'results.json and PNG figures to --out. Experiments: '
                                   'safety-table, semantic, ackermann, active-perception.')
    p.add_argument('name', help='experiment name (safety-table, semantic, ackermann, '
                                'active-perception)')
    p.add_argument('--trials', type=int, default=None,
                   help='trials per scene and method (default: the setting\'s own)')
    p.add_argument('--seed', type=int, default=0, help='random seed (default 0)')
    p.add_argument('--out', default=None, help='output directory (default results/NAME)')
    p.add_argument('--quick', action='store_true',
                   help='the small CI setting (few trials, small scenes)')
    p.add_argument('--update-results', default=None, metavar='DOCS_MD', nargs='?',
                   const='docs/RESULTS.md',
                   help='regenerate DOCS_MD (default docs/RESULTS.md) from the output folders '
                        'next to --out')
    p.add_argument('--workers', type=int, default=1,
                   help='worker processes for independent trials (default 1)')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='override one field of the experiment\'s settings (repeatable), e.g. '
                        '--set baseline_trials=2 --set sizes=100000,200000')
    p.add_argument('--json', action='store_true', help='print the summary as one JSON object')
    p.set_defaults(func=run)
    return p


def run(args):
    import json
    import os
    import sys
    from semsafe_ros.experiments import load
    mod = load(args.name)
    out = args.out or os.path.join('results', args.name)
    if args.trials is not None and args.trials <= 0:
        raise ValueError('--trials must be positive')
    progress = (lambda msg: print(msg, file=sys.stderr, flush=True))
    if args.workers < 1:
        raise ValueError('--workers must be >= 1')
    cli = ' '.join(a for a in sys.argv[1:] if a != args.name and a != 'experiment') \
        if sys.argv[0].endswith('semsafe') else ''
    overrides = parse_overrides(mod.Settings, args.set)
    summary = mod.main(trials=args.trials, seed=args.seed, out_dir=out, quick=args.quick,
                       progress=progress, workers=args.workers, cli=cli, **overrides)
    if args.update_results:
        from semsafe_ros.experiments.results import write_results
        write_results(os.path.dirname(os.path.abspath(out)), args.update_results)
    if args.json:
        print(json.dumps({k: v for k, v in summary.items() if k != 'settings'}, default=str))
    else:
        print(open(summary['table']).read())
    return 0


def parse_overrides(settings_cls, items):
    """KEY=VALUE strings -> typed settings fields (lists: comma-separated)."""
    import dataclasses
    fields = {f.name: f for f in dataclasses.fields(settings_cls)}
    out = {}
    for item in items:
        if '=' not in item:
            raise ValueError(f'--set expects KEY=VALUE, got {item!r}')
        k, v = item.split('=', 1)
        if k not in fields:
            raise ValueError(f'unknown setting {k!r}; settings: {", ".join(fields)}')
        default = fields[k].default
        if isinstance(default, (tuple, list)):
            kind = type(default[0]) if default else float
            out[k] = tuple(kind(x) for x in v.split(',') if x)
        elif isinstance(default, bool):
            out[k] = v.lower() in ('1', 'true', 'yes')
        elif isinstance(default, (int, float, str)):
            out[k] = type(default)(float(v)) if isinstance(default, int) else type(default)(v)
        else:
            out[k] = v
    return out
