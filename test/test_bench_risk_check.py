"""scripts/bench_risk_check.py: the grid's barrier check and min_rho agree on a real band."""
import importlib.util
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_bench_risk_check_agrees_on_the_office_band(capsys):
    spec = importlib.util.spec_from_file_location('bench_risk_check',
                                                  ROOT / 'scripts' / 'bench_risk_check.py')
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.main(['--kind', 'office', '--seed', '0', '--repeat', '1'])
    out = capsys.readouterr().out
    assert 'agree: True' in out and 'risk-band cells' in out and 'machine:' in out
