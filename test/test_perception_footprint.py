"""The closed-form footprint information model (render/footprint.py) against the exact pair
renderer (render/information.py), and its use as the perception utility's default model.

Tolerances are the measured agreement (docs/perception.md, "Footprint model") with a
margin; every scene and pose set is seeded, so a failure means the model changed.
The behaviour tests (I larger facing poorly observed on-path Gaussians, falling as views
are added, the gradient turning toward the uncertain region) run on both models in
test_perception_utility.py and test_perception_plant.py.
"""
import numpy as np
import pytest

from semsafe_ros.map.gaussians import GaussianMap
from semsafe_ros.perception import MaskParams, PerceptionParams, PerceptionUtility
from semsafe_ros.perception.agreement import compare_models, random_poses
from semsafe_ros.render.camera import PinholeCamera
from semsafe_ros.render.footprint import FootprintModel, FootprintParams, footprint_information
from semsafe_ros.render.information import SensorNoise, position_information
from semsafe_ros.render.splat import map_tensors
from semsafe_ros.render.synthetic import room_map

RES = (40, 30)
pytestmark = pytest.mark.usefixtures('one_torch_thread')


@pytest.mark.parametrize('sigma', [0.02, 0.05, 0.1])
def test_one_gaussian_is_the_closed_form_integral(sigma):
    # A lone splat 2 m ahead (1-6 px footprint at 80x60): no occlusion, nothing behind, so
    # the colour information is exactly the footprint integral up to pixel sampling and
    # the renderer's 1/255 cut (measured within 2-8 %).
    cam = PinholeCamera.primesense().scaled(80, 60)
    g = GaussianMap.from_covariances(np.array([[0.1, -0.05, 2.0]]),
                                     np.diag([sigma ** 2, (0.7 * sigma) ** 2, (0.5 * sigma) ** 2])[None],
                                     opacity=np.array([0.7]), rgb=np.array([[0.8, 0.4, 0.2]]))
    noise = SensorNoise(use_depth=False)
    He = position_information(g, cam, np.eye(4), noise)[0]
    Hf = footprint_information(g, cam, np.eye(4), noise)[0]
    np.testing.assert_allclose(np.diag(Hf), np.diag(He), rtol=0.1)
    assert abs(Hf[0, 1]) <= 0.1 * np.sqrt(Hf[0, 0] * Hf[1, 1]) + 1e-9 * Hf[0, 0]


def test_agreement_with_the_exact_model_on_the_plant(plant_map):
    # 30k of the real splat, a 2,800-Gaussian ball at its centre, 10 poses around it at
    # 0.8-1.6 units: measured ratio 1.08 (IQR 1.06-1.11), rank correlation 0.99, gradient
    # cosine 0.99/0.98/0.74, per-Gaussian trace rank correlation 0.94.
    g = plant_map.subset(np.random.default_rng(0).permutation(len(plant_map))[:30000])
    c = 0.5 * np.add(*g.bounds())
    ids = np.flatnonzero((np.linalg.norm(g.means - c, axis=1) < 0.15) & (g.opacity >= 0.1))
    r = compare_models(g, random_poses(c, 10, seed=1), ids, PerceptionParams(resolution=RES),
                       gradient_poses=3)
    assert r['seen_poses'] == 10
    assert 0.8 < r['ratio_median'] < 1.25          # I_c means the same for both models
    assert r['rel_error_median'] < 0.25
    assert r['spearman'] > 0.9                     # which view is more informative
    assert r['grad_cosine_median'] > 0.8           # where to turn
    assert min(r['grad_cosines']) > 0.5
    assert r['trace_spearman_median'] > 0.8        # which Gaussians a view informs


def test_agreement_with_the_exact_model_in_the_room():
    # Synthetic room of 20k surface Gaussians, a 2,000-Gaussian ball around a box, 10 poses
    # at 0.5-1.5 m: measured ratio 0.90 (IQR 0.55-1.24), rank correlation 0.93, gradient
    # cosine 0.99/0.91. Opaque surfaces are the hard case (what lies behind a surface
    # splat at its flank is its neighbours or a far wall: a factor 2 either way per pose).
    g = room_map(20000)
    c = np.array([2.5, 2.0, 1.0])
    ids = np.flatnonzero(np.linalg.norm(g.means - c, axis=1) < 1.6)
    r = compare_models(g, random_poses(c, 10, distance=(0.5, 1.5), height=0.3, seed=2), ids,
                       PerceptionParams(resolution=RES), gradient_poses=3)
    assert r['seen_poses'] >= 8
    assert 0.6 < r['ratio_median'] < 1.6
    assert r['spearman'] > 0.8
    assert r['grad_cosine_median'] > 0.7
    assert r['trace_spearman_median'] > 0.4


def test_default_model_and_gradient_and_the_exact_model_still_available():
    p = PerceptionParams()
    assert p.model == 'footprint' and p.gradient_mode == 'autograd'
    assert PerceptionParams(model='exact').gradient_mode == 'fd'
    assert PerceptionParams(model='footprint', gradient='fd').gradient_mode == 'fd'
    with pytest.raises(ValueError):
        PerceptionParams(model='magic')
    with pytest.raises(ValueError):
        PerceptionParams(gradient='magic')
    with pytest.raises(ValueError):
        FootprintParams(depth_bin=0.0)
    with pytest.raises(ValueError):
        FootprintParams(levels=0)


def test_bad_input_and_empty_views():
    g = room_map(5000)
    fm = FootprintModel(map_tensors(g, 'cpu'))
    cam = PinholeCamera.primesense().scaled(*RES)
    # nothing in front of the camera: zero blocks, not NaN
    away = np.eye(4)
    away[:3, 3] = (-50.0, -50.0, -50.0)
    H, d = fm.information(away, np.arange(10), cam, SensorNoise())
    assert H.shape == (10, 3, 3) and float(H.abs().sum()) == 0.0 and d['visible'] == 0
    H, _ = fm.information(np.eye(4), np.zeros(0, dtype=np.int64), cam, SensorNoise())
    assert H.shape == (0, 3, 3)
    with pytest.raises(ValueError):
        fm.information(np.eye(4), [len(g)], cam, SensorNoise())
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError):
        fm.information(bad, np.arange(10), cam, SensorNoise())
    u = PerceptionUtility(g, params=PerceptionParams(resolution=RES))
    with pytest.raises(ValueError):
        u.evaluate([0, 0, np.nan, 0])
    v = u.evaluate([2.5, 2.0, 1.0, 0.0], ids=np.arange(0, len(g), 7))
    assert np.isfinite(v.info) and np.all(np.isfinite(v.grad_pose))
