"""compile_kernels (run by scripts/setup.sh and by the barrier node at start-up) compiles
every kernel signature a real evaluation then uses: evaluating the real splat afterwards
compiles nothing more, whether the map is float64 (PLY) or float32 (map messages)."""
import pytest

torch = pytest.importorskip('torch')
nb = pytest.importorskip('semsafe_ros.render.footprint_kernels')

from semsafe_ros.perception.utility import PerceptionUtility, compile_kernels  # noqa: E402
from semsafe_ros.safety import BarrierParams, SafetyBarrier  # noqa: E402

pytestmark = pytest.mark.usefixtures('one_torch_thread')


def _signatures():
    return {name: set(getattr(nb, name).signatures) for name in dir(nb)
            if hasattr(getattr(nb, name), 'signatures')}


@pytest.mark.parametrize('dtype', ['float64', 'float32'])
def test_nothing_left_to_compile_after_the_warm_up(plant_map, dtype):
    compile_kernels(threads=(1,))
    before = _signatures()
    assert before['masked_prep'] and before['occlusion_factors']  # it did compile
    gmap = plant_map.copy()
    for f in ('means', 'quats', 'log_scales', 'opacity_logits', 'f_dc'):
        setattr(gmap, f, getattr(gmap, f).astype(dtype))
    util = PerceptionUtility(gmap, min_rho_fn=SafetyBarrier(gmap, BarrierParams()).min_rho)
    v = util.evaluate((-1.0, 0.0, 0.0, 0.2))
    assert v.visible > 0
    util.evaluate((-1.0, 0.1, 0.0, 0.2), gradient=False)
    after = _signatures()
    new = {k: after[k] - before.get(k, set()) for k in after}
    assert not any(new.values()), {k: v for k, v in new.items() if v}


@pytest.mark.parametrize('preset', [None, 'ACTIVE'])
def test_importing_the_package_makes_openmp_wait_passively_unless_told(preset):
    # libgomp (shared by torch and numba) reads OMP_WAIT_POLICY when torch loads it: the
    # package sets it before any torch import, and leaves a user's own choice alone
    import os
    import subprocess
    import sys
    env = {k: v for k, v in os.environ.items() if k != 'OMP_WAIT_POLICY'}
    if preset:
        env['OMP_WAIT_POLICY'] = preset
    out = subprocess.run(
        [sys.executable, '-c', 'import sys, semsafe_ros, os; assert "torch" not in sys.modules;'
         ' print(os.environ["OMP_WAIT_POLICY"])'],
        env=env, capture_output=True, text=True, check=True).stdout.strip()
    assert out == (preset or 'PASSIVE')
