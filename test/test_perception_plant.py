"""Active-perception behaviour on the real trained splat data/splats/plant.ply.

A random 5000-Gaussian subset keeps the test fast; the camera is 1.2 units from
the plant, the default path runs straight through it (world z up, robot looking
along +x), the mask is a tube of radius 0.15 around that path.
"""
import numpy as np
import pytest

from semsafe_ros.perception import MaskParams, PerceptionParams, PerceptionUtility

pytestmark = pytest.mark.usefixtures('one_torch_thread')


@pytest.fixture(params=['footprint', 'exact'])
def plant_setup(plant_map, request):
    g = plant_map.subset(np.random.default_rng(0).permutation(len(plant_map))[:5000])
    c = 0.5 * np.add(*g.bounds())
    params = PerceptionParams(resolution=(40, 30), model=request.param,
                              mask=MaskParams(r_min=0.15, beta_1=0.0, spacing=0.1))
    u = PerceptionUtility(g, params=params)
    front = np.r_[c + [-1.2, 0.0, 0.0], 0.0]
    ids = u.masked(u.nominal_path(front))
    assert 200 < len(ids) < len(g) // 2  # the tube through the plant, not the whole plant
    return u, c, front, ids


def test_plant_views_of_the_path_score_and_observed_views_score_less(plant_setup):
    u, c, front, ids = plant_setup
    side = np.r_[c + [0.0, -1.2, 0.0], np.pi / 2]   # the same tube seen from the side
    away = front.copy()
    away[3] = np.pi
    first = {k: u.evaluate(p, ids=ids, gradient=False) for k, p in
             (('front', front), ('side', side), ('away', away))}
    assert first['front'].info > 0 and first['side'].info > 0
    assert first['away'].info == 0.0 and first['away'].visible == 0
    # Execute the front view: the front becomes well observed, the side view now gains more.
    u.observe(front)
    after = {k: u.evaluate(p, ids=ids, gradient=False) for k, p in (('front', front), ('side', side))}
    # (with the default 1 cm position prior one view cuts the front's gain about 4x)
    assert after['front'].info < 0.5 * first['front'].info
    assert after['side'].info < first['side'].info
    # The executed view's own gain falls most: relative to its first value the front view
    # lost more than the side view did.
    assert (after['front'].info / first['front'].info
            < after['side'].info / first['side'].info)
    # And it keeps falling as views are added.
    u.observe(front)
    assert u.evaluate(front, ids=ids, gradient=False).info < after['front'].info


def test_plant_gradient_turns_the_camera_back_to_the_path(plant_setup):
    u, c, front, ids = plant_setup
    # Turned 0.5 rad either way the plant sits at the edge of the 62 degree view: the yaw
    # gradient points back towards it.
    left = u.evaluate(np.r_[front[:3], 0.5], ids=ids)
    right = u.evaluate(np.r_[front[:3], -0.5], ids=ids)
    assert left.grad_pose[3] < 0 < right.grad_pose[3]
    assert left.info > 0 and right.info > 0
