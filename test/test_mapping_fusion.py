"""GaussianFusion on analytic box scenes: geometry, invalid depth, free space, budget, prior, H_i."""
import numpy as np
import pytest

from semsafe_ros.map.gaussians import PositionUncertainty
from semsafe_ros.mapping.fusion import FusionParams, GaussianFusion
from semsafe_ros.mapping.synthetic import Box, BoxScene, render_view
from semsafe_ros.render.camera import PinholeCamera, look_at

CAM = PinholeCamera.primesense().scaled(160, 120)
ROOM = BoxScene(room=Box((2.5, 2.0, 1.3), (5.0, 4.0, 2.6), class_id=1))


def params(**kw):
    kw.setdefault('pixel_stride', 1)
    kw.setdefault('information', False)
    return FusionParams(**kw)


def wall_view(x=2.5, dist=2.0, target_z=1.3):
    """Camera in the room looking at the y = 4 wall from ``dist`` away."""
    return look_at((x, 4.0 - dist, 1.3), (x, 4.0, target_z))


def fuse(scene, poses, **kw):
    f = GaussianFusion(params(**kw))
    for T in poses:
        depth, rgb, _ = render_view(scene, CAM, T)
        f.integrate(rgb, depth, CAM, T)
    return f


def test_plane_gaussians_lie_on_the_wall_and_are_flat():
    scene = BoxScene(room=ROOM.room)
    f = fuse(scene, [wall_view(2.5), wall_view(2.45), wall_view(2.55)])
    g = f.map
    assert len(g) > 100
    on_wall = np.abs(g.means[:, 1] - 4.0) < 0.05
    assert on_wall.mean() > 0.5
    gw = g.subset(on_wall)
    np.testing.assert_allclose(gw.means[:, 1], 4.0, atol=1e-6)   # exact depth: exact plane
    assert np.abs(gw.normals[:, 1]).min() > 0.99                  # normal along -y (facing us)
    assert (gw.normals[:, 1] < 0).all()
    # Flat: thin along the normal, tangent axes bounded by the voxel and above the footprint.
    s = np.sort(gw.scales, axis=1)
    assert (s[:, 0] <= 0.11 * s[:, 1] + 1e-9).all()
    assert (s[:, 2] <= f.params.voxel_size + 1e-12).all()
    R = gw.rotations
    assert np.abs(R[:, 1, 2]).min() > 0.99  # 3rd axis = normal
    foot = f.params.footprint_scale * 2.0 / CAM.fx
    assert (s[:, 1] >= 0.9 * foot).all()


def test_reseeing_updates_instead_of_growing():
    f = GaussianFusion(params())
    T = wall_view()
    depth, rgb, _ = render_view(ROOM, CAM, T)
    s1 = f.integrate(rgb, depth, CAM, T)
    assert s1.new > 0 and s1.updated == 0
    assert len(f) == 0 and f.tentative == s1.new       # one sighting: tentative only
    s2 = f.integrate(rgb, depth, CAM, T)
    assert s2.new == 0 and s2.updated == s1.new and len(f) == s1.new
    op2 = f.map.opacity.copy()
    f.integrate(rgb, depth, CAM, T)
    assert (f.map.opacity > op2).all()                    # occupancy evidence grows


def test_invalid_depth_is_ignored_and_uint16_matches_float():
    T = wall_view()
    depth, rgb, _ = render_view(ROOM, CAM, T)
    bad = depth.copy()
    bad[:40] = np.nan
    bad[40:60] = 0.0
    bad[60:70] = np.inf
    bad[70:80] = 50.0          # beyond max_depth
    bad[80:85] = -1.0
    f = GaussianFusion(params(min_observations=1))
    st = f.integrate(rgb, bad, CAM, T)
    assert st.points == np.isfinite(depth[85:]).sum()
    assert np.isfinite(f.map.means).all()
    # All invalid: nothing is added, nothing crashes.
    st = GaussianFusion(params()).integrate(rgb, np.full_like(depth, np.nan), CAM, T)
    assert st.points == 0 and st.gaussians == 0
    # uint16 millimetres give the same map as float metres (up to the 1 mm quantisation).
    mm = np.round(depth * 1000).astype(np.uint16)
    a = GaussianFusion(params(min_observations=1))
    b = GaussianFusion(params(min_observations=1))
    a.integrate(rgb, mm, CAM, T)
    b.integrate(rgb, mm.astype(np.float32) / 1000, CAM, T)
    np.testing.assert_allclose(a.map.means, b.map.means, atol=1e-6)


def test_bad_inputs_raise_clear_errors():
    f = GaussianFusion(params())
    T = wall_view()
    depth, rgb, _ = render_view(ROOM, CAM, T)
    with pytest.raises(ValueError, match='camera'):
        f.integrate(rgb, depth[:, :100], CAM, T)
    with pytest.raises(ValueError, match='4x4'):
        f.integrate(rgb, depth, CAM, np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match='rgb'):
        f.integrate(rgb[:50], depth, CAM, T)
    with pytest.raises(ValueError):
        FusionParams(voxel_size=0)


def test_free_space_removes_an_object_that_moved_away():
    person = Box((2.5, 3.0, 1.0), (0.4, 0.4, 1.6), class_id=3)
    with_p = BoxScene(room=ROOM.room, boxes=[person])
    poses = [wall_view(2.5 + 0.02 * k) for k in range(4)]
    f = fuse(with_p, poses)
    near = lambda g: ((np.abs(g.means - [2.5, 3.0, 1.0]) <= [0.25, 0.25, 0.85]).all(axis=1))
    assert near(f.map).sum() > 50
    total_seen = 0
    for T in poses * 3:          # the person has left: the wall behind is seen through them
        depth, rgb, _ = render_view(ROOM, CAM, T)
        total_seen += f.integrate(rgb, depth, CAM, T).seen_through
    assert total_seen > 0
    assert near(f.map).sum() == 0
    assert (np.abs(f.map.means[:, 1] - 4.0) < 0.05).sum() > 100   # the wall stays


def test_voxel_budget_bounds_the_map():
    f = fuse(ROOM, [wall_view(2.5), wall_view(2.5)], max_gaussians=150)
    assert len(f) <= 150 and len(f.s['keys']) <= 150
    g = fuse(ROOM, [wall_view(2.5), wall_view(2.5)], voxel_size=0.1)
    h = fuse(ROOM, [wall_view(2.5), wall_view(2.5)], voxel_size=0.05)
    assert 0 < len(g) < len(h)


def test_prior_map_is_kept_and_extended():
    # Prior: what two views of the wall produced; then continue from a view further along.
    prior = fuse(ROOM, [wall_view(1.5), wall_view(1.5)]).map
    f = GaussianFusion(params())
    f.load_prior(prior)
    assert len(f) == len(prior)
    T = wall_view(3.5)
    depth, rgb, _ = render_view(ROOM, CAM, T)
    f.integrate(rgb, depth, CAM, T)
    f.integrate(rgb, depth, CAM, T)
    g = f.map
    assert len(g) > len(prior)
    np.testing.assert_allclose(g.means[:len(prior)], prior.means)   # prior layer first, kept
    # New Gaussians only where the prior had no voxel.
    from semsafe_ros.mapping.fusion import voxel_keys
    pk = set(voxel_keys(prior.means, 0.03).tolist())
    nk = voxel_keys(g.means[len(prior):], 0.03)
    assert not any(k in pk for k in nk.tolist())


def test_information_shrinks_sigma_pos_monotonically_and_is_largest_at_edges():
    f = GaussianFusion(params(information=True, info_width=80, info_height=60))
    model = PositionUncertainty(noise_var=1e-4, reg=1.0)
    poses = [wall_view(2.5 + 0.03 * k) for k in range(5)]
    depth, rgb, _ = render_view(ROOM, CAM, poses[0])
    f.integrate(rgb, depth, CAM, poses[0])
    f.integrate(rgb, depth, CAM, poses[0])
    g = f.map
    probe = np.argsort(np.abs(g.means[:, 0] - 2.6) + np.abs(g.means[:, 2] - 1.3))[:20]  # centre
    keys = voxel_keys_of(f, probe)
    traces = []
    for T in poses[1:]:
        depth, rgb, _ = render_view(ROOM, CAM, T)
        f.integrate(rgb, depth, CAM, T)
        rows = rows_of(f, keys)
        traces.append(np.trace(f.map.position_covariance(model)[rows], axis1=1, axis2=2))
    traces = np.array(traces)
    assert (np.diff(traces, axis=0) < 0).all()      # every added view shrinks Sigma_pos
    g = f.map
    tr = np.trace(g.position_covariance(model), axis1=1, axis2=2)
    wall = np.abs(g.means[:, 1] - 4.0) < 0.05
    x, z = g.means[wall, 0], g.means[wall, 2]
    r = np.hypot((x - x.mean()) / np.ptp(x), (z - z.mean()) / np.ptp(z))
    edge, centre = r > np.quantile(r, 0.9), r < np.quantile(r, 0.3)
    assert np.median(tr[wall][edge]) > 2 * np.median(tr[wall][centre])


def voxel_keys_of(f, rows):
    return f.s['keys'][f._map_rows[rows]]


def rows_of(f, keys):
    f.map  # refresh _map_rows
    fused_keys = f.s['keys'][f._map_rows]
    order = np.argsort(fused_keys)
    return order[np.searchsorted(fused_keys[order], keys)]


def test_prior_gaussians_accumulate_information_too():
    T = wall_view(2.5)
    depth, rgb, _ = render_view(ROOM, CAM, T)
    prior = fuse(ROOM, [T, T]).map
    prior.info = None                           # a trained splat carries no information
    f = GaussianFusion(params(information=True))
    f.load_prior(prior)
    f.integrate(rgb, depth, CAM, T)
    g = f.map
    tr = np.trace(g.info[:len(prior)], axis1=1, axis2=2)
    assert (tr > 0).mean() > 0.9
    before = tr.copy()
    f.add_view_information(CAM, T)               # a node may add views on its own timer
    assert (np.trace(f.map.info[:len(prior)], axis1=1, axis2=2) >= before).all()


@pytest.mark.parametrize('with_prior', [False, True])
def test_pipelined_information_equals_in_line(with_prior):
    # the worker's H_i of a view is added, by voxel key / prior id, after the next frame's
    # geometric update: the same map as computing it in line, also when that frame prunes
    # Gaussians in between (a person walks away; the prior holds them in one case)
    person = Box((2.5, 3.0, 1.0), (0.4, 0.4, 1.6), class_id=3)
    with_p = BoxScene(room=ROOM.room, boxes=[person])
    poses = [wall_view(2.45 + 0.05 * k) for k in range(3)]
    frames = [(with_p, T) for T in poses] + [(ROOM, T) for T in poses * 4]
    prior = fuse(with_p, poses[:2]).map if with_prior else None
    maps, pruned = [], []
    for pipelined in (False, True):
        f = GaussianFusion(params(information=True, info_async=pipelined, pixel_stride=2))
        if prior is not None:
            f.load_prior(prior)
        pruned.append(sum(f.integrate(*render_view(scene, CAM, T)[1::-1], CAM, T).pruned
                          for scene, T in frames))
        maps.append(f.map)
    a, b = maps
    assert pruned[0] == pruned[1] > 0 and len(a) == len(b)
    np.testing.assert_array_equal(a.means, b.means)
    assert np.trace(a.info, axis1=1, axis2=2).min() > 0
    np.testing.assert_allclose(b.info, a.info, rtol=1e-9, atol=1e-12 * np.abs(a.info).max())


def test_tangent_position_std_bounds_sigma_pos_in_the_surface_only():
    """tangent_position_std: a fused Gaussian's exported information gains 1/std^2 along its
    tangents, so its in-plane std is at most that; along the normal nothing changes, and the
    accumulated state (what views add to) is untouched."""
    poses = [wall_view(2.5), wall_view(2.5)]
    plain = fuse(ROOM, poses, information=True, info_width=80, info_height=60)
    tang = fuse(ROOM, poses, information=True, info_width=80, info_height=60,
                tangent_position_std=0.015)
    a, b = plain.map, tang.map
    np.testing.assert_array_equal(a.means, b.means)
    model = PositionUncertainty(reg=16.0)            # the prior std 0.25 m of the experiment
    n = b.normals
    tang_proj = np.eye(3)[None] - n[:, :, None] * n[:, None, :]
    np.testing.assert_allclose(b.info - a.info, tang_proj / 0.015 ** 2, rtol=1e-12)
    cov_a, cov_b = a.position_covariance(model), b.position_covariance(model)
    t1 = np.cross(n, np.array([0.0, 0.0, 1.0]))
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    along = lambda c, u: np.einsum('ni,nij,nj->n', u, c, u)   # noqa: E731
    assert (np.sqrt(along(cov_b, t1)) <= 0.015 + 1e-12).all()
    assert np.median(np.sqrt(along(cov_a, t1))) > 2 * 0.015   # views alone: wider in-plane
    # along the normal it only adds information (the views' H couples normal and tangents)
    assert (along(cov_b, n) <= along(cov_a, n) * (1 + 1e-9)).all()
    np.testing.assert_array_equal(tang.s['info'], plain.s['info'])
    with pytest.raises(ValueError, match='tangent_position_std'):
        FusionParams(tangent_position_std=-1.0)
