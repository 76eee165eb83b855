"""What the experiments share: output folders, markdown tables, figures, metrics."""
from __future__ import annotations

import json
import pathlib
import time
from typing import Dict, List, Sequence

import numpy as np

from ..bench.common import machine  # noqa: F401  (re-exported for the experiments)


def cli_settings(cli: str) -> List[str]:
    """The ``key=value`` settings of a command line (a variant of the standard run)."""
    return [a for a in cli.split() if '=' in a and not a.startswith('-')]


def markdown_table(header: Sequence[str], rows: List[Sequence]) -> str:
    def fmt(v):
        if isinstance(v, float):
            if not np.isfinite(v):
                return '—'
            return f'{v:.3g}' if abs(v) < 1000 else f'{v:.0f}'
        return str(v)
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    lines += ['| ' + ' | '.join(fmt(v) for v in r) + ' |' for r in rows]
    return '\n'.join(lines) + '\n'


def pyplot():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


class Output:
    """An experiment's folder: table.md, results.json and figures."""

    def __init__(self, out_dir, name: str):
        self.dir = pathlib.Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.name = name
        self.t0 = time.perf_counter()
        self.figures: List[str] = []

    def figure(self, fig, stem: str) -> str:
        path = self.dir / f'{stem}.png'
        fig.savefig(path, dpi=110, bbox_inches='tight')
        pyplot().close(fig)
        self.figures.append(path.name)
        return str(path)

    def finish(self, title: str, settings: dict, table_md: str, results: dict,
               notes: str = '') -> dict:
        wall = time.perf_counter() - self.t0
        meta = {'experiment': self.name, 'settings': settings, 'machine': machine(),
                'wall_s': wall, 'figures': self.figures}
        sets = cli_settings(settings.get('cli', ''))
        if sets:   # a variant of the standard run: say which in its heading
            title = f'{title} [{", ".join(sets)}]'
        md = [f'## {title}', '',
              f'Command: `semsafe experiment {self.name} ' + settings.get('cli', '') + '`  ',
              f'Settings: ' + ', '.join(f'{k}={v}' for k, v in settings.items() if k != 'cli')
              + '  ',
              f'Machine: {meta["machine"]["cores"]} cores, {meta["machine"]["cpu"]}; '
              f'wall time {wall:.0f} s', '', table_md]
        if notes:
            md += [notes, '']
        md += [f'![{f}]({f})' for f in self.figures]
        (self.dir / 'table.md').write_text('\n'.join(md) + '\n')
        (self.dir / 'results.json').write_text(json.dumps(dict(meta, results=results), indent=1,
                                                          default=_json_default))
        return dict(meta, results=results, table=str(self.dir / 'table.md'))


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def goal_progress(positions: np.ndarray, start, goal) -> float:
    """1 - closest distance to the goal / initial distance (1 = reached)."""
    d0 = float(np.linalg.norm(np.asarray(goal) - np.asarray(start)))
    dmin = float(np.min(np.linalg.norm(positions - np.asarray(goal), axis=1)))
    return 1.0 - dmin / max(d0, 1e-12)


def summarise(values: Dict[str, list]) -> Dict[str, float]:
    return {k: float(np.mean(v)) if len(v) else float('nan') for k, v in values.items()}
