"""`semsafe bench <name>`: rerunnable benchmarks, one module per benchmark.

Each benchmark lives in ``semsafe_ros/bench/<name>.py`` with
``add_parser(subparsers)`` (same rule as the CLI: only argparse at the top
level, heavy imports inside the run function). To add one, add its name and
module to BENCHMARKS below (a one-line edit).
"""
import importlib

BENCHMARKS = {
    'barrier': 'semsafe_ros.bench.barrier',
    'map': 'semsafe_ros.bench.map_io',
    'qp': 'semsafe_ros.bench.qp',
    'mapping': 'semsafe_ros.bench.mapping',
    'render': 'semsafe_ros.bench.render',
    'perception': 'semsafe_ros.bench.perception',
    'refine': 'semsafe_ros.bench.refine',
}


def add_parser(sub):
    p = sub.add_parser('bench', help='run a benchmark (see "semsafe bench --help")',
                       description='Rerunnable benchmarks; each prints a table, or JSON with '
                                   '--json, and the machine it ran on.')
    bsub = p.add_subparsers(dest='bench', metavar='<benchmark>')
    for module in BENCHMARKS.values():
        importlib.import_module(module).add_parser(bsub)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    return p
