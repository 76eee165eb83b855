"""docs/RESULTS.md assembly: the contents table, the order of runs and each run's anchor."""
import dataclasses

from semsafe_ros.experiments import semantic
from semsafe_ros.experiments.common import Output
from semsafe_ros.experiments.results import (differences_from_defaults, section_facts,
                                             write_results)


def _run(root, name, cli='', **changes):
    s = dataclasses.replace(semantic.Settings(), **changes)
    settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(s).items()}
    settings['cli'] = cli
    Output(root / name, semantic.NAME).finish('Semantic test', settings, '| a |\n|---|\n| 1 |\n',
                                              results={})


def test_contents_put_todays_defaults_first_and_name_what_differs(tmp_path):
    root = tmp_path / 'runs'
    _run(root, 'a-variant', cli='--set seeds=2', seeds=2)     # sorts first by name
    _run(root, 'a-two-off', cli='--set seeds=2 --set steps=10', seeds=2, steps=10)
    _run(root, 'b-default')
    docs = tmp_path / 'docs' / 'RESULTS.md'
    text = write_results(root, docs) and docs.read_text()
    contents, _, sections = text.partition('<a id=')
    assert (contents.index('`b-default`') < contents.index('`a-variant`')
            < contents.index('`a-two-off`'))      # the closer to today's defaults first
    line = next(r for r in contents.splitlines() if '`a-variant`' in r)
    assert 'seeds=2 (now 3)' in line and "today's defaults" not in line
    assert "today's defaults |" in next(r for r in contents.splitlines() if '`b-default`' in r)
    # each run gets its own anchor and names itself in its heading
    assert text.index('<a id="b-default">') < text.index('<a id="a-variant">')
    assert '## Semantic test [seeds=2] (run `a-variant`)' in text


def test_differences_name_removed_and_newer_settings():
    facts = section_facts('## T\n\nCommand: `semsafe experiment semantic --out x`  \n'
                          "Settings: kinds=['room'], seeds=3, gone=1, steps=1500  \n"
                          'Machine: 2 cores, CPU; wall time 5 s\n')
    assert facts['experiment'] == 'semantic' and facts['settings']['kinds'] == "['room']"
    assert facts['machine'] == '2 cores, CPU; wall time 5 s'
    diff = differences_from_defaults('semantic', facts['settings'])
    assert diff[0].startswith("kinds=['room'] (now [")
    assert 'gone=1 (no longer a setting)' in diff
    assert diff[-1].startswith('predates: dt')     # dt and the rest are not on that line
    assert differences_from_defaults('no-such', facts['settings']) is None
    assert differences_from_defaults('semantic', {}) is None


def test_settings_added_since_read_as_what_the_run_did():
    # a run from before the car's back-up: the car's did not back up, a unicycle's could not
    from semsafe_ros.experiments.results import compare_to_defaults
    car, _ = compare_to_defaults('active-perception', {'dynamics': 'ackermann', 'steps': '1200'})
    assert 'backup_hold=0.0 (now 2.0)' in car
    uni, newer = compare_to_defaults('active-perception', {'steps': '1200'})
    assert not any(c.startswith('backup_hold') for c in uni) and 'backup_hold' not in newer
    assert 'camera_model' not in newer and 'dynamics' not in newer
