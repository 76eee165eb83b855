"""Information utility I = tr(H H_prior^-1) over the trajectory mask, h_p and its pose gradient."""
import numpy as np
import pytest
import torch

from semsafe_ros.map.gaussians import GaussianMap
from semsafe_ros.perception.mask import MaskParams
from semsafe_ros.perception.pose import camera_to_world
from semsafe_ros.perception.utility import (PerceptionParams, PerceptionUtility,
                                            prior_information)
from semsafe_ros.render.information import information_utility, position_information
from semsafe_ros.render.synthetic import plane_map

pytestmark = pytest.mark.usefixtures('one_torch_thread')

RES = (40, 30)


@pytest.fixture(params=['footprint', 'exact'])
def model(request):
    """The behaviour tests hold for both information models."""
    return request.param


def wall(center=(2.0, 0.0, 0.0), size=(3.0, 1.0), spacing=0.08, seed=0, **kw):
    """A wall facing -x (towards a camera at the origin looking along +x)."""
    return plane_map(center, (0, 1, 0), (0, 0, 1), size[0], size[1], spacing, thickness=0.005,
                     rng=np.random.default_rng(seed), **kw)


def small_mask(r):
    return MaskParams(r_min=r, beta_1=0.0, spacing=0.0)


# A path that runs along the wall, 0.3 in front of it: the whole wall is trajectory-relevant.
ALONG_WALL = np.array([[1.7, -1.5, 0.0], [1.7, 1.5, 0.0]])


def whole_map_info(u, ids, pose):
    """Reference: I from rendering the whole map (no view-set culling)."""
    T = camera_to_world(pose, u.mount)
    H = position_information(u._tensors, u.render_camera, T, u.noise, ids=ids)
    prior = prior_information(u.gmap.info, ids, u.params.reg)
    return u.pixel_scale / (3 * len(ids)) * float(information_utility(torch.as_tensor(H), prior))


def test_view_set_gives_the_whole_map_result_value_and_fd_gradient():
    # A half-transparent panel in front of a wall: the masked panel's information depends on
    # what lies behind it (revealed when it moves) and what occludes it.
    panel = wall((2.0, 0.4, 0.0), (0.6, 0.6), opacity=0.6, seed=1)
    back = wall((2.6, 0.0, 0.0), (3.0, 1.5), seed=2)
    occluder = wall((1.0, 0.2, 0.1), (0.15, 0.15), opacity=0.5, seed=3)
    gmap = panel.concatenate(back).concatenate(occluder)
    params = PerceptionParams(resolution=RES, dtype='float64', mask=small_mask(0.3), model='exact')
    u = PerceptionUtility(gmap, params=params)
    ids = u.masked(np.array([[1.9, 0.4, 0.0]]))
    assert 0 < len(ids) < len(panel) + 10
    pose = np.array([0.0, 0.05, 0.02, 0.1])
    v = u.evaluate(pose, ids=ids)
    assert v.info == pytest.approx(whole_map_info(u, ids, pose), rel=1e-9)
    value_only = u.evaluate(pose, ids=ids, gradient=False)
    assert value_only.rendered < len(gmap)  # the cull did drop something
    assert value_only.info == pytest.approx(v.info, rel=1e-12)
    # The central differences render every stepped view from the one swept set: same numbers.
    rendered, _, steps = u.view_set(camera_to_world(pose), ids, fd=True)
    for k, h in enumerate((steps[0],) * 3 + (steps[1],)):
        e = np.zeros(4)
        e[k] = h
        fd = (whole_map_info(u, ids, pose + e) - whole_map_info(u, ids, pose - e)) / (2 * h)
        assert v.grad_pose[k] == pytest.approx(fd, rel=1e-6, abs=1e-9 * abs(v.info))
    # Behind-the-mask Gaussians matter: an occluders-only render would be wrong here.
    behind = rendered[((gmap.means[rendered] - pose[:3]) @ [1, 0, 0]) > 2.3]
    assert len(behind) > 0


def test_info_is_larger_facing_poorly_observed_on_path_gaussians(model):
    gmap = wall()
    u = PerceptionUtility(gmap, params=PerceptionParams(model=model, resolution=RES))
    ids = u.masked(ALONG_WALL)
    assert len(ids) == len(gmap)
    left = gmap.means[:, 1] > 0  # +y: what the robot sees when it turns left (yaw > 0)
    gmap.info = np.zeros((len(gmap), 3, 3))
    gmap.info[left] = 1e5 * np.eye(3)  # the left half is well observed
    facing_left = u.evaluate([0, 0, 0, 0.5], ids=ids)
    facing_right = u.evaluate([0, 0, 0, -0.5], ids=ids)
    assert facing_right.info > 2.0 * facing_left.info > 0
    # Straight ahead, the gradient turns the camera towards the poorly observed right half.
    ahead = u.evaluate([0, 0, 0, 0.0], ids=ids)
    assert ahead.grad_pose[3] < 0
    assert ahead.h_p == pytest.approx(ahead.info - u.params.info_threshold)
    h_p, grad = ahead.row()
    assert h_p == ahead.h_p and grad.shape == (4,)


def test_off_path_gaussians_do_not_count(model):
    ahead = wall((2.0, 0.0, 0.0), (1.0, 1.0))
    side = plane_map((0.0, 2.0, 0.0), (1, 0, 0), (0, 0, 1), 1.0, 1.0, 0.05, thickness=0.005,
                     rng=np.random.default_rng(4))  # a wall to the left, off the path
    gmap = ahead.concatenate(side)
    u = PerceptionUtility(gmap, params=PerceptionParams(model=model, resolution=RES, mask=small_mask(0.3)))
    path = u.nominal_path([0, 0, 0, 0])  # straight 2 m ahead along +x: reaches the front wall
    ids = u.masked(path)
    assert len(ids) and np.all(ids < len(ahead))
    facing_path = u.evaluate([0, 0, 0, 0.0], path=path)
    facing_side = u.evaluate([0, 0, 0, np.pi / 2], path=path)
    assert facing_path.info > 0 and facing_path.visible == len(ids)
    assert facing_side.info == 0.0 and facing_side.h_p == -u.params.info_threshold
    # The same side wall, on the path this time, does score.
    side_path = np.array([[0.0, 0.0, 0.0], [0.0, 1.8, 0.0]])
    assert u.evaluate([0, 0, 0, np.pi / 2], path=side_path).info > 0


def test_info_falls_as_views_are_added_and_observe_is_the_mappers_accumulation(model):
    gmap = wall()
    u = PerceptionUtility(gmap, params=PerceptionParams(model=model, resolution=RES))
    ids = u.masked(ALONG_WALL)
    pose = [0.0, 0.0, 0.0, 0.2]
    # observe() adds exactly what the mapper adds per frame: the whole-map information
    # at the mapper's information resolution.
    H = position_information(gmap, u.camera.scaled(80, 60), camera_to_world(pose), u.noise)
    assert u.observe(pose) > 0
    np.testing.assert_allclose(gmap.info, H, rtol=1e-6, atol=1e-6 * np.abs(H).max())
    values = [u.evaluate(pose, ids=ids, gradient=False).info]
    for _ in range(3):
        u.observe(pose)
        values.append(u.evaluate(pose, ids=ids, gradient=False).info)
    assert all(a > b > 0 for a, b in zip(values, values[1:]))
    # Once observed, another view adds a fraction of what is there (roughly 1/n along the
    # directions the view constrains), not the prior-dominated value of a fresh map
    # (prior: 1 cm position std, PositionUncertainty.reg).
    assert values[3] < 0.8 * values[1]
    fresh = PerceptionUtility(wall(), params=PerceptionParams(model=model, resolution=RES))
    assert fresh.evaluate(pose, ids=ids, gradient=False).info > 3 * values[0]


def test_autograd_gradient_matches_finite_differences_on_a_smooth_scene():
    # Few large, half-transparent Gaussians at 80x60: I is smooth at the scale of the step.
    rng = np.random.default_rng(5)
    n = 12
    means = np.column_stack([rng.uniform(1.5, 2.5, n), rng.uniform(-0.6, 0.6, n),
                             rng.uniform(-0.4, 0.4, n)])
    covs = np.array([np.diag(rng.uniform(0.1, 0.2, 3) ** 2) for _ in range(n)])
    gmap = GaussianMap.from_covariances(means, covs, opacity=rng.uniform(0.3, 0.6, n),
                                        rgb=rng.uniform(0.1, 0.9, (n, 3)))
    pose = np.array([0.1, -0.05, 0.03, 0.05])
    path = np.array([[2.0, 0.0, 0.0]])
    base = dict(resolution=(80, 60), dtype='float64', mask=small_mask(1.0), model='exact')
    auto = PerceptionUtility(gmap, params=PerceptionParams(gradient='autograd', **base))
    fd = PerceptionUtility(gmap, params=PerceptionParams(gradient='fd', fd_pixels=1e-3, **base))
    a, b = auto.evaluate(pose, path=path), fd.evaluate(pose, path=path)
    assert a.info == pytest.approx(b.info, rel=1e-12)
    # x and z (forward, up) move the footprints smoothly: autograd is the derivative.
    np.testing.assert_allclose(a.grad_pose[[0, 2]], b.grad_pose[[0, 2]], rtol=1e-5)
    # y and yaw slide the footprints across the pixel grid: the renderer's pixel boxes
    # (alpha >= 1/255) gain and lose edge pixels, small jumps that FD sees and autograd not.
    np.testing.assert_allclose(a.grad_pose[[1, 3]], b.grad_pose[[1, 3]], rtol=0.3)
    assert np.abs(a.grad_pose).min() > 0


def test_smoothed_gradient_follows_the_trend_of_info():
    # the exact model's default FD gradient (test_perception_footprint checks the footprint
    # model's autograd gradient against it)
    gmap = wall()
    u = PerceptionUtility(gmap, params=PerceptionParams(resolution=RES, model='exact'))
    ids = u.masked(ALONG_WALL)
    yaws = np.array([-0.4, -0.3, 0.3, 0.4])
    vals = [u.evaluate([0, 0, 0, y], ids=ids) for y in yaws]
    for (y0, v0), (y1, v1) in [((yaws[0], vals[0]), (yaws[1], vals[1])),
                               ((yaws[2], vals[2]), (yaws[3], vals[3]))]:
        secant = (v1.info - v0.info) / (y1 - y0)
        mid = 0.5 * (v0.grad_pose[3] + v1.grad_pose[3])
        assert np.sign(mid) == np.sign(secant)
        assert mid == pytest.approx(secant, rel=0.4)
    # Facing away from the middle of the wall, the gradient turns back towards it.
    assert vals[0].grad_pose[3] > 0 and vals[-1].grad_pose[3] < 0


def test_bad_input_gives_clear_errors(model):
    with pytest.raises(ValueError):
        PerceptionUtility(GaussianMap.empty())
    gmap = wall(size=(0.5, 0.5))
    u = PerceptionUtility(gmap, params=PerceptionParams(model=model, resolution=RES))
    with pytest.raises(ValueError):
        u.evaluate([0, 0, np.nan, 0])
    with pytest.raises(ValueError):
        u.evaluate([0, 0, 0, 0], path=np.zeros((0, 3)))
    nowhere = u.evaluate([0, 0, 0, 0], path=[[50.0, 50.0, 50.0]])
    assert nowhere.masked == 0 and nowhere.info == 0.0 and np.all(nowhere.grad_pose == 0)
    bad = gmap.copy()
    bad.means[3, 1] = np.nan
    with pytest.raises(ValueError):
        PerceptionUtility(bad)
    with pytest.raises(ValueError):
        PerceptionParams(gradient='magic')
    with pytest.raises(ValueError):
        PerceptionParams(resolution=(0, 10))
    with pytest.raises(ValueError, match='dtype'):
        PerceptionParams(dtype='float16')
    with pytest.raises(ValueError, match='model'):
        PerceptionParams(model='magic')


def test_row_feeds_the_control_cores_perception_row(model):
    # The QP's perception row takes (h_p, grad w.r.t. (x, y, z, yaw)); for a unicycle facing
    # a wall whose right half is unobserved, the row asks for a negative turn rate.
    from semsafe_ros.control import RowGains, perception_row
    from semsafe_ros.control.dynamics import Unicycle
    gmap = wall()
    u = PerceptionUtility(gmap, params=PerceptionParams(model=model, resolution=RES, info_threshold=1e9))
    gmap.info = np.zeros((len(gmap), 3, 3))
    gmap.info[gmap.means[:, 1] > 0] = 1e5 * np.eye(3)
    v = u.evaluate([0, 0, 0, 0], ids=u.masked(ALONG_WALL))
    a, b = perception_row(Unicycle(), np.zeros(3), *v.row(), RowGains())
    assert v.h_p < 0 and b > 0          # I below I_c: the row demands that I rise
    assert a[1] == pytest.approx(v.grad_pose[3]) and a[1] < 0   # ... by turning right
