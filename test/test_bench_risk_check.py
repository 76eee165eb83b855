"""scripts/bench_risk_check.py: the grid's barrier check and min_rho agree on a real band."""
from script_module import load_script


def test_bench_risk_check_agrees_on_the_office_band(capsys):
    load_script('bench_risk_check').main(['--kind', 'office', '--seed', '0', '--repeat', '1'])
    out = capsys.readouterr().out
    assert 'agree: True' in out and 'risk-band cells' in out and 'machine:' in out
