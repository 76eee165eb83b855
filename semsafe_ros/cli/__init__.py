"""`semsafe`: the offline command-line tool.

Each subcommand lives in its own module ``semsafe_ros/cli/<name>.py`` with
``add_parser(subparsers)`` that registers it (and sets ``func``). Modules
import only argparse at the top level so that ``semsafe --help`` stays fast;
heavy imports go inside the command's function.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

# Order shown in --help. Add a module name here when adding a subcommand.
SUBCOMMANDS = ['inspect', 'smoke', 'bag', 'scene', 'barrier', 'bench', 'simulate', 'experiment', 'map', 'label', 'sim', 'render', 'info',
               'footprint']


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows a flag's default where it says something: not for None (no value, or one the
    help text explains), switches, or help that already states its default."""

    def _get_help_string(self, action):
        text = action.help or ''
        if ('(default' in text or action.default in (None, argparse.SUPPRESS)
                or isinstance(action.default, bool)):
            return text
        return super()._get_help_string(action)


def strict_json(obj) -> str:
    """JSON that strict parsers accept: non-finite floats (an empty map's +inf) become null."""
    import json
    import math

    def clean(v):
        if isinstance(v, float):
            return v if math.isfinite(v) else None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v
    return json.dumps(clean(obj), allow_nan=False)


def parse_size(s: str, what: str = '--size', max_pixels: int = 64_000_000):
    """'WxH' -> (W, H) positive ints (image sizes on the command line); ``what`` names the flag
    in the error."""
    parts = str(s).lower().split('x')
    try:
        w, h = (int(v) for v in parts)
    except ValueError:
        raise ValueError(f'{what} must be WxH (e.g. 80x60), got {s!r}') from None
    if len(parts) != 2 or w < 1 or h < 1:
        raise ValueError(f'{what} must be WxH with positive integers, got {s!r}')
    if w * h > max_pixels:
        raise ValueError(f'{what} {s!r} out of range (at most {max_pixels} pixels)')
    return w, h


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='semsafe',
        description='SemSafe-3DGS offline tools: inspect maps, evaluate the safety barrier, '
                    'benchmark, map RGB-D sequences, simulate, and play/record bags.',
        epilog='Run "semsafe <command> --help" for the options of one command.')
    parser.add_argument('-v', '--verbose', action='store_true', help='debug logging')
    sub = parser.add_subparsers(dest='command', metavar='<command>')
    for name in SUBCOMMANDS:
        importlib.import_module(f'{__name__}.{name}').add_parser(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format='%(levelname)s %(name)s: %(message)s')
    if not getattr(args, 'func', None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (FileNotFoundError, ValueError) as e:
        # Bad input is the user's to fix: one clear line, no traceback.
        print(f'semsafe {args.command}: error: {e}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == '__main__':
    sys.exit(main())
