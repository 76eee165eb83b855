"""Raycast RGB-D/class camera and ground-truth collision checking."""
import math

import numpy as np
import pytest

from semsafe_ros.sim.collision import (MeshCollision, RobotBody, SplatCollision,
                                       point_ellipsoid_distance)
from semsafe_ros.sim.scenes import Scene, SceneObject, make_scene
from semsafe_ros.sim.sensors import (NO_CLASS, CameraIntrinsics, CameraMount, DepthNoise,
                                     RaycastCamera, backproject, pose_matrix)

SMALL = CameraIntrinsics(80, 60, 66.0, 66.0, 39.5, 29.5)


def _wall_scene():
    """One wall 3 m ahead (x = 3) of the origin, plus a floor."""
    objs = [SceneObject('wall', np.array([3.05, 0.0, 1.25]), np.array([0.1, 10.0, 2.5])),
            SceneObject('floor', np.array([0.0, 0.0, -0.025]), np.array([10.0, 10.0, 0.05])),
            SceneObject('person', np.array([1.5, 2.0, 0.85]), np.array([0.4, 0.4, 1.7]),
                        shape='cylinder')]
    from semsafe_ros.sim.scenes import class_table
    return Scene('test', 0, objs, class_table(), np.zeros(4), np.array([5.0, 0, 0]),
                 np.array([[-5, -5, 0], [5, 5, 2.5]]))


def test_depth_is_exact_z_depth_and_classes_match():
    s = _wall_scene()
    cam = RaycastCamera(s.mesh, SMALL)
    f = cam.render_from_base(pose_matrix(0, 0, 0, 0), CameraMount((0.0, 0.0, 1.0)))
    # Rows above the horizon hit the wall plane x = 3.0 at z-depth exactly 3.0.
    wall = f.class_id == s.class_index('wall')
    assert wall.sum() > 0.3 * wall.size
    np.testing.assert_allclose(f.depth[wall], 3.0, atol=1e-4)
    floor = f.class_id == s.class_index('floor')
    assert floor.any() and (f.class_id[:5] != s.class_index('floor')).all()
    # Back-projected points land on the surfaces they came from.
    pts = backproject(f)
    assert np.all((np.abs(pts[:, 0] - 3.0) < 1e-3) | (np.abs(pts[:, 2]) < 1e-3))
    assert f.rgb.shape == (60, 80, 3) and f.rgb.dtype == np.uint8
    assert f.depth.dtype == np.float32


def test_turning_toward_a_person_sees_it_and_sky_is_no_class():
    s = _wall_scene()
    cam = RaycastCamera(s.mesh, SMALL)
    yaw = math.atan2(2.0, 1.5)
    f = cam.render_from_base(pose_matrix(0, 0, 0, yaw), CameraMount((0.0, 0.0, 1.0), pitch=-0.6))
    person = f.class_id == s.class_index('person')
    assert person.sum() > 20
    d = f.depth[person]
    assert d.min() > 1.5 and d.max() < 2.6   # z-depth <= range, range = 2.5 - radius ~ 2.3
    assert (f.class_id == NO_CLASS).any()
    assert not np.isfinite(f.depth_exact[f.class_id == NO_CLASS]).any()


def test_noise_model_statistics_and_determinism():
    s = _wall_scene()
    noise = DepthNoise(sigma_0=0.01, sigma_2=0.0, dropout=0.2, invalid_value=0.0)
    cam = RaycastCamera(s.mesh, SMALL, noise, seed=4)
    T = pose_matrix(0, 0, 0, 0) @ CameraMount((0.0, 0.0, 1.0)).T_base_camera()
    a, b, c = cam.render(T, 7), cam.render(T, 7), cam.render(T, 8)
    np.testing.assert_array_equal(a.depth, b.depth)
    assert not np.array_equal(a.depth, c.depth)
    wall = a.class_id == s.class_index('wall')
    valid = wall & (a.depth > 0)
    assert 0.7 < valid.sum() / wall.sum() < 0.9
    err = a.depth[valid] - 3.0
    assert abs(err.mean()) < 0.003 and 0.008 < err.std() < 0.012
    with pytest.raises(ValueError):
        DepthNoise(dropout=1.5)
    with pytest.raises(ValueError):
        cam.render(np.full((4, 4), np.nan))


def test_point_ellipsoid_distance_matches_dense_sampling():
    rng = np.random.default_rng(1)
    a = np.array([1.0, 0.3, 0.002])
    u = rng.normal(size=(200000, 3))
    surf = u / np.linalg.norm(u, axis=1, keepdims=True) * a
    y = rng.normal(0, 1.0, (50, 3))
    d = point_ellipsoid_distance(y, np.broadcast_to(a, y.shape))
    brute = np.array([np.linalg.norm(surf - p, axis=1).min() for p in y])
    assert np.all(d <= brute + 1e-9)          # exact distance is never above a sampled one
    assert np.all(brute - d < 5e-3)            # and the dense sample gets close to it
    assert point_ellipsoid_distance(np.zeros((1, 3)), a[None])[0] == 0.0   # inside


def test_splat_collision_exact_against_brute_force(plant_map):
    sc = SplatCollision(plant_map, opacity_min=0.1, k_sigma=1.0)
    rng = np.random.default_rng(2)
    lo, hi = plant_map.bounds()
    pts = rng.uniform(lo - 0.2, hi + 0.2, (6, 3))
    keep = plant_map.opacity_mask(0.1)
    all_idx = np.arange(int(keep.sum()))
    for p in pts:
        d, i = sc.nearest(p, horizon=5.0)
        brute = sc._exact(p, all_idx).min()
        assert d == pytest.approx(brute, abs=1e-9)
    body = RobotBody.ball(0.05)
    far = sc.check(body, pose_matrix(5.0, 5.0, 5.0, 0.0), horizon=1.0)
    assert not far.collided and far.clearance >= 1.0 - 0.05
    inside = sc.check(body, pose_matrix(*plant_map.means[keep][0], 0.0))
    assert inside.collided
    with pytest.raises(ValueError):
        sc.nearest(np.array([np.nan, 0, 0]))


def test_mesh_collision_distances_inside_and_classes():
    s = _wall_scene()
    mc = MeshCollision(s)
    d = mc.distance(np.array([[0.0, -2.0, 1.0], [2.5, 0.0, 1.0], [3.05, 0.0, 1.0], [0, 0, 0.1]]))
    np.testing.assert_allclose(d[:2], [3.0, 0.5], atol=1e-4)
    assert d[2] == 0.0                      # inside the wall
    assert d[3] > 1.0                       # the floor is not an obstacle
    body = RobotBody.ball(0.3, height=1.0)
    c = mc.check(body, pose_matrix(2.8, 0, 0, 0))
    assert c.collided and c.clearance == pytest.approx(-0.1, abs=1e-4)
    assert s.class_names[c.class_id] == 'wall'
    by = mc.distance_by_class(np.array([[1.5, 1.0, 1.0]]))
    assert by['person'][0] == pytest.approx(0.8, abs=0.02) and by['wall'][0] > 1.0


def test_footprint_covers_the_rectangle():
    body = RobotBody.footprint(0.5, 0.3, height=0.1, rear_overhang=0.1)
    xs = np.linspace(-0.1, 0.4, 21)
    ys = np.linspace(-0.15, 0.15, 7)
    g = np.array([[x, y, 0.1] for x in xs for y in ys])
    d = np.linalg.norm(g[:, None, :] - body.balls[None, :, :3], axis=2) - body.radii
    assert (d.min(axis=1) <= 1e-9).all()


def test_room_scene_start_is_collision_free():
    for kind in ('room', 'corridor', 'office'):
        s = make_scene(kind, 0)
        mc = MeshCollision(s)
        c = mc.check(RobotBody.ball(0.25, 0.3), pose_matrix(*s.start[:3], s.start[3]))
        assert not c.collided and c.clearance > 0.2


def test_splat_camera_agrees_with_the_raycast_mesh():
    """The ground-truth splat, rendered with the project's renderer, looks like its mesh."""
    from semsafe_ros.sim.scenes import sample_splat
    from semsafe_ros.sim.sensors import SplatCamera
    s = _wall_scene()
    s._splat = sample_splat(s.mesh, s.classes, density=400.0, seed=0)
    intr = CameraIntrinsics(40, 30, 33.0, 33.0, 19.5, 14.5)
    T = pose_matrix(0, 0, 0, 0) @ CameraMount((0.0, 0.0, 1.0)).T_base_camera()
    ray = RaycastCamera(s.mesh, intr).render(T)
    spl = SplatCamera(s.splat, intr).render(T)
    wall = (ray.class_id == s.class_index('wall')) & (spl.class_id == s.class_index('wall'))
    assert wall.sum() > 0.25 * wall.size
    assert np.median(np.abs(spl.depth[wall] - ray.depth[wall])) < 0.02
    agree = np.mean(spl.class_id[ray.class_id != NO_CLASS] == ray.class_id[ray.class_id != NO_CLASS])
    assert agree > 0.8


def test_splat_camera_median_depth_is_the_first_surface():
    """Median depth (default) returns the surface a ray is mostly stopped by: nearer the mesh
    than the expected depth, no return where the accumulated opacity stays below min_alpha."""
    from semsafe_ros.render.splat import render_map
    from semsafe_ros.sim.scenes import sample_splat
    from semsafe_ros.sim.sensors import SplatCamera
    s = _wall_scene()
    splat = sample_splat(s.mesh, s.classes, density=150.0, seed=0)
    intr = CameraIntrinsics(40, 30, 33.0, 33.0, 19.5, 14.5)
    T = pose_matrix(0, 0, 0, 0) @ CameraMount((0.0, 0.0, 1.0)).T_base_camera()
    ray = RaycastCamera(s.mesh, intr).render(T)
    err = {}
    for mode in ('median', 'expected'):
        cam = SplatCamera(splat, intr, depth_mode=mode)
        fr = cam.render(T)
        both = np.isfinite(ray.depth_exact) & np.isfinite(fr.depth_exact)
        err[mode] = np.abs(fr.depth_exact[both] - ray.depth_exact[both])
        faint = render_map(splat, cam._cam, T).alpha.numpy() < cam.min_alpha
        assert np.all(~np.isfinite(fr.depth_exact[faint])) and np.all(fr.depth[faint] == 0)
        assert np.all(fr.class_id[faint] == NO_CLASS)
    assert np.mean(err['median'] <= 0.05) > np.mean(err['expected'] <= 0.05)
    assert np.median(err['median']) < 0.02
    with pytest.raises(ValueError, match='depth_mode'):
        SplatCamera(splat, intr, depth_mode='mode')
    with pytest.raises(ValueError, match='min_alpha'):
        SplatCamera(splat, intr, min_alpha=1.0)
