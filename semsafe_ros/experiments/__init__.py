"""The paper's experiments (section IV) on the simulator and the method's libraries.

Each experiment module has ``NAME``, ``Settings`` (the full setting, with a
``quick()`` CI setting) and ``main(trials, seed, out_dir, quick, progress)``
returning the summary it also writes to ``out_dir`` (table.md, results.json,
PNG figures). docs/RESULTS.md is generated from those folders by
:func:`semsafe_ros.experiments.results.write_results`.
"""
import importlib

# name -> module (imported lazily: each pulls in the control and safety stacks).
EXPERIMENTS = {
    'safety-table': 'semsafe_ros.experiments.safety_table',
    'semantic': 'semsafe_ros.experiments.semantic',
    'ackermann': 'semsafe_ros.experiments.ackermann',
    'active-perception': 'semsafe_ros.experiments.active_perception',
}


def load(name: str):
    if name not in EXPERIMENTS:
        raise ValueError(f'unknown experiment {name!r}; choose one of {", ".join(EXPERIMENTS)}')
    return importlib.import_module(EXPERIMENTS[name])
