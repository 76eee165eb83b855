"""Fisher information blocks against the exact J^T J, pose gradient, visibility."""
import numpy as np
import pytest
import torch

from semsafe_ros.render import PinholeCamera, look_at, map_tensors, render, render_map
from semsafe_ros.render.information import (SensorNoise, information_utility,
                                            position_information, visibility)
from semsafe_ros.render.synthetic import plane_map, room_map, stacked_planes

F64 = torch.float64


pytestmark = pytest.mark.usefixtures('one_torch_thread')


def tiny_scene(n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=F64) * 0.15 + torch.tensor([0, 0, 2.0], dtype=F64)
    quats = torch.randn(n, 4, generator=g, dtype=F64)
    ls = torch.log(torch.rand(n, 3, generator=g, dtype=F64) * 0.15 + 0.05)
    op = torch.rand(n, generator=g, dtype=F64) * 0.6 + 0.35
    col = torch.rand(n, 3, generator=g, dtype=F64)
    return dict(means=means, quats=quats, log_scales=ls, opacity=op, colors=col)


def exact_fisher(ts, cam, T, noise, bg):
    """Full 3N x 3N J^T Sigma^-1 J from torch.autograd.functional.jacobian of the render."""
    n = ts['means'].shape[0]
    rest = (ts['quats'], ts['log_scales'], ts['opacity'], ts['colors'])
    r = render(ts['means'], *rest, cam, T, background=bg, t_min=0.0)
    H = torch.zeros(3 * n, 3 * n, dtype=F64)
    if noise.use_depth:
        Jd = torch.autograd.functional.jacobian(
            lambda m: render(m, *rest, cam, T, background=bg, t_min=0.0).depth,
            ts['means']).reshape(-1, 3 * n)
        wd = (r.alpha >= noise.depth_alpha_min).reshape(-1, 1) / noise.depth_sigma(r.depth).reshape(-1, 1)
        H += (Jd * wd).T @ (Jd * wd)
    if noise.use_color:
        Jc = torch.autograd.functional.jacobian(
            lambda m: render(m, *rest, cam, T, background=bg, t_min=0.0).color,
            ts['means']).reshape(-1, 3 * n)
        H += Jc.T @ Jc / noise.color_sigma ** 2
    return H


def diag_blocks(H):
    n = H.shape[0] // 3
    return torch.stack([H[3 * i:3 * i + 3, 3 * i:3 * i + 3] for i in range(n)])


@pytest.mark.parametrize('noise', [SensorNoise(), SensorNoise(use_color=False),
                                   SensorNoise(use_depth=False, color_sigma=0.1),
                                   SensorNoise(depth_alpha_min=0.0, depth_sigma_quad=0.0)],
                         ids=['rgbd', 'depth', 'color', 'depth-all-pixels'])
@pytest.mark.parametrize('seed', [0, 1])
def test_blocks_equal_exact_jacobian_diagonal(noise, seed):
    ts = tiny_scene(seed=seed)
    cam = PinholeCamera(20.0, 20.0, 7.5, 5.5, 16, 12)
    T = look_at([0.05, -0.1, 0.0], [0, 0, 2.0], up=[0, -1, 0])
    bg = torch.tensor([0.2, 0.3, 0.1], dtype=F64)
    H_exact = exact_fisher(ts, cam, T, noise, bg)
    H = position_information(ts, cam, T, noise, background=bg, t_min=0.0)
    ref = diag_blocks(H_exact).numpy()
    assert np.abs(ref).max() > 1.0                      # the scene is informative
    assert np.allclose(H, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
    # and the dropped off-diagonal blocks are not nothing (the approximation is real)
    off = H_exact.clone()
    for i in range(ts['means'].shape[0]):
        off[3 * i:3 * i + 3, 3 * i:3 * i + 3] = 0
    assert off.norm() > 0


def test_blocks_psd_and_ids_subset():
    room = room_map(target_gaussians=5_000)
    cam = PinholeCamera.primesense(40, 30)
    T = look_at([0.5, 0.5, 1.5], [4.0, 3.5, 1.0], up=[0, 0, 1])
    H = position_information(room, cam, T, dtype=torch.float64)
    assert H.shape == (len(room), 3, 3) and np.isfinite(H).all()
    assert np.allclose(H, np.swapaxes(H, 1, 2))
    ev = np.linalg.eigvalsh(H)
    assert ev.min() > -1e-9 * ev.max()
    vis = visibility(room, cam, T, dtype=torch.float64)
    seen = vis > 0
    assert (np.trace(H, axis1=1, axis2=2)[~seen] == 0).all()   # unseen Gaussians gain nothing
    assert (np.trace(H, axis1=1, axis2=2)[seen] > 0).mean() > 0.9
    ids = np.flatnonzero(seen)[::7][::-1]
    assert np.allclose(position_information(room, cam, T, ids=ids, dtype=torch.float64), H[ids])


def test_depth_information_falls_with_range():
    # the same wall seen from 1 m and 3 m: depth noise grows as z^2, so the information
    # along the viewing axis (z) per Gaussian drops
    wall = plane_map([0, 0, 0], [1, 0, 0], [0, 1, 0], 1.0, 1.0, spacing=0.02)
    cam = PinholeCamera.primesense(80, 60)
    noise = SensorNoise(use_color=False)
    Hz = []
    for dist in (1.0, 3.0):
        T = look_at([0, 0, -dist], [0, 0, 0], up=[0, -1, 0])
        H = position_information(wall, cam, T, noise, dtype=torch.float64)
        Hz.append(H[:, 2, 2].sum())
    assert Hz[0] > 3 * Hz[1] > 0


def test_occluded_gaussian_gets_no_information():
    wall = plane_map([0, 0, 2.0], [1, 0, 0], [0, 1, 0], 3.0, 3.0, spacing=0.03, opacity=0.99)
    hidden = plane_map([0, 0, 2.5], [1, 0, 0], [0, 1, 0], 0.2, 0.2, spacing=0.03)
    front = plane_map([0, 0, 1.5], [1, 0, 0], [0, 1, 0], 0.2, 0.2, spacing=0.03)
    scene = wall.concatenate(hidden).concatenate(front)
    cam = PinholeCamera.primesense(80, 60)
    H = position_information(scene, cam, np.eye(4), dtype=torch.float64)
    tr = np.trace(H, axis1=1, axis2=2)
    nw, nh = len(wall), len(hidden)
    assert tr[nw:nw + nh].max() < 1e-6 * tr[nw + nh:].mean()
    vis = visibility(scene, cam, np.eye(4))
    assert vis[nw:nw + nh].max() < 1e-3 and vis[nw + nh:].min() > 0.1


def test_pose_gradient_matches_finite_differences():
    ts = tiny_scene(seed=2)
    cam = PinholeCamera(20.0, 20.0, 7.5, 5.5, 16, 12)
    T0 = torch.as_tensor(look_at([0.05, -0.1, 0.0], [0, 0, 2.0], up=[0, -1, 0]))
    H_prior = torch.eye(3, dtype=F64).expand(6, 3, 3) * 10.0

    def utility(t):
        T = T0.clone()
        T[:3, 3] = T0[:3, 3] + t
        H = position_information(ts, cam, T, differentiable=True)
        return information_utility(H, H_prior)
    t = torch.zeros(3, dtype=F64, requires_grad=True)
    (g,) = torch.autograd.grad(utility(t), t)
    eps = 1e-6
    fd = torch.stack([(utility(eps * e) - utility(-eps * e)) / (2 * eps)
                      for e in torch.eye(3, dtype=F64)])
    assert g.abs().max() > 1e-3
    assert torch.allclose(g, fd, rtol=1e-4, atol=1e-6 * fd.abs().max())


def test_information_utility_is_blockwise_trace():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(4, 3, 3))
    H = torch.as_tensor(A @ np.swapaxes(A, 1, 2))
    B = rng.normal(size=(4, 3, 3))
    P = torch.as_tensor(B @ np.swapaxes(B, 1, 2) + 3 * np.eye(3))
    ref = sum(np.trace(H[i].numpy() @ np.linalg.inv(P[i].numpy())) for i in range(4))
    assert float(information_utility(H, P)) == pytest.approx(ref, rel=1e-10)


def test_noise_validation_and_float32_agrees():
    with pytest.raises(ValueError):
        SensorNoise(depth_sigma0=0.0)
    with pytest.raises(ValueError):
        SensorNoise(depth_alpha_min=1.5)
    room = room_map(target_gaussians=3_000)
    cam = PinholeCamera.primesense(40, 30)
    T = look_at([0.5, 0.5, 1.5], [4.0, 3.5, 1.0], up=[0, 0, 1])
    H64 = position_information(room, cam, T, dtype=torch.float64)
    H32 = position_information(room, cam, T, dtype=torch.float32)
    tr64, tr32 = np.trace(H64, axis1=1, axis2=2), np.trace(H32, axis1=1, axis2=2)
    assert abs(tr32.sum() - tr64.sum()) < 1e-3 * tr64.sum()


def test_plant_information_and_visibility(plant_map):
    lo, hi = plant_map.bounds()
    c = 0.5 * (lo + hi)
    T = look_at(c + [0, 0, 1.5], c, up=[0, -1, 0])
    cam = PinholeCamera.primesense(80, 60)
    H = position_information(plant_map, cam, T)
    vis = visibility(plant_map, cam, T)
    tr = np.trace(H, axis1=1, axis2=2)
    assert np.isfinite(H).all() and (vis > 0).sum() > 1000
    # Gaussians on the camera's side of the plant are better observed than those behind
    z = (plant_map.means - T[:3, 3]) @ T[:3, 2]
    near, far = z < np.percentile(z, 25), z > np.percentile(z, 75)
    assert tr[near].mean() > 2 * tr[far].mean()
    assert vis[near].mean() > 2 * vis[far].mean()
    r = render_map(plant_map, cam, T)
    assert np.isclose(vis.sum(), float(r.alpha.sum()), rtol=1e-3)


def test_mean_jacobian_is_the_exact_jacobian():
    from semsafe_ros.render.information import fisher_from_jacobian, mean_jacobian
    ts = tiny_scene(seed=4)
    cam = PinholeCamera(20.0, 20.0, 7.5, 5.5, 16, 12)
    T = look_at([0.05, -0.1, 0.0], [0, 0, 2.0], up=[0, -1, 0])
    bg = torch.tensor([0.2, 0.3, 0.1], dtype=F64)
    noise = SensorNoise(depth_alpha_min=0.0)
    rest = (ts['quats'], ts['log_scales'], ts['opacity'], ts['colors'])
    Jd = torch.autograd.functional.jacobian(
        lambda m: render(m, *rest, cam, T, background=bg, t_min=0.0).depth,
        ts['means']).reshape(-1, 6, 3)
    Jc = torch.autograd.functional.jacobian(
        lambda m: render(m, *rest, cam, T, background=bg, t_min=0.0).color,
        ts['means']).reshape(-1, 3, 6, 3)
    mj = mean_jacobian(ts, cam, T, noise, background=bg)
    dense_d = torch.zeros_like(Jd)
    dense_d[mj.pixel, mj.gaussian] = mj.depth
    dense_c = torch.zeros_like(Jc)
    dense_c[mj.pixel, :, mj.gaussian] = mj.color
    assert Jd.abs().max() > 0.1 and Jc.abs().max() > 0.1
    assert torch.allclose(dense_d, Jd, atol=1e-10) and torch.allclose(dense_c, Jc, atol=1e-10)
    # and the full sparse J^T J agrees with the dense autograd one
    H = fisher_from_jacobian(mj, 6, cam.num_pixels, noise).toarray()
    assert np.allclose(H, exact_fisher(ts, cam, T, noise, bg).numpy(), rtol=1e-9, atol=1e-6)


def test_early_termination_changes_blocks_negligibly():
    # six stacked opaque layers: most (pixel, Gaussian) pairs lie behind T < 1e-4. The pairs in
    # front keep exact gradients (their sums over what lies behind still see every pair); only
    # the terminated pairs' own terms are dropped
    scene, plane = stacked_planes()
    cam = PinholeCamera.primesense(64, 48)
    T = look_at([0.05, 0.0, 0.0], [0, 0, 2.0], up=[0, -1, 0])
    assert render_map(scene, cam, T).num_pairs < 0.5 * render_map(scene, cam, T, t_min=0.0).num_pairs
    H_all = position_information(scene, cam, T, dtype=torch.float64, t_min=0.0)
    H = position_information(scene, cam, T, dtype=torch.float64)
    norm = np.linalg.norm(H_all, axis=(1, 2))
    err = np.linalg.norm(H - H_all, axis=(1, 2))
    assert np.linalg.norm(H - H_all) < 1e-6 * np.linalg.norm(H_all)
    assert err.max() < 1e-6 * norm.max()
    front = np.flatnonzero(plane == 0)
    assert np.allclose(H[front], H_all[front], rtol=1e-9, atol=1e-9 * norm.max())


def test_band_threads_give_the_same_blocks():
    # threads=2 cuts the view into row bands processed by two Python threads: the same
    # blocks up to summation order
    room = room_map(target_gaussians=4_000)
    cam = PinholeCamera.primesense(80, 60)
    T = look_at([0.5, 0.5, 1.5], [4.0, 3.5, 1.0], up=[0, 0, 1])
    H1 = position_information(room, cam, T, dtype=torch.float64)
    H2 = position_information(room, cam, T, dtype=torch.float64, threads=2)
    assert np.abs(H1).max() > 0
    assert np.allclose(H2, H1, rtol=1e-9, atol=1e-10 * np.abs(H1).max())   # float64 rounding
    # and a band split really happened: the bands cover the image between them
    from semsafe_ros.render.splat import project, row_bands
    ts = map_tensors(room, 'cpu', torch.float64)
    proj = project(ts['means'], ts['quats'], ts['log_scales'], ts['opacity'], ts['colors'], cam, T)
    box = proj.box
    total = int(((box[:, 1] - box[:, 0] + 1) * (box[:, 3] - box[:, 2] + 1)).sum())
    bands = row_bands(proj, total // 2 + 1)
    assert len(bands) >= 2 and bands[0][0] == 0 and bands[-1][1] == cam.height


@pytest.mark.parametrize('noise', [SensorNoise(), SensorNoise(use_color=False),
                                   SensorNoise(use_depth=False, color_sigma=0.1),
                                   SensorNoise(depth_alpha_min=0.0, depth_sigma_quad=0.0)],
                         ids=['rgbd', 'depth', 'color', 'depth-all-pixels'])
def test_compiled_moments_match_the_torch_bands_on_the_plant(plant_map, noise):
    """backend='numba' (render/information_kernels.py) against the torch row bands, float64:
    the same blocks up to summation order, with early termination, a background colour and
    a subset of ids (the compiled path projects too: information_kernels.project); and on
    the float32 map tensors the mapper uses, the kernel stays nearer the float64 blocks than
    the bands (it projects and sums in float64, the bands in float32)."""
    pytest.importorskip('numba')
    cam = PinholeCamera.primesense(80, 60)
    bg = torch.tensor([0.2, 0.3, 0.1], dtype=F64)
    for eye, t_min in (([0.0, -0.3, -1.6], 1e-4), ([0.9, 0.1, -1.0], 0.0)):
        T = look_at(eye, [0.0, 0.0, 0.0], up=[0, -1, 0])
        ref = position_information(plant_map, cam, T, noise, dtype=F64, background=bg,
                                   t_min=t_min, backend='torch')
        H = position_information(plant_map, cam, T, noise, dtype=F64, background=bg,
                                 t_min=t_min, backend='numba')
        scale = np.abs(ref).max()
        assert scale > 0 and (np.abs(ref).reshape(len(ref), -1).max(1) > 0).sum() > 1000
        assert np.allclose(H, ref, rtol=1e-9, atol=1e-10 * scale)
    ids = np.arange(0, len(plant_map), 7)
    sub = position_information(plant_map, cam, T, noise, dtype=F64, background=bg, ids=ids,
                               t_min=t_min, backend='numba')
    assert np.allclose(sub, H[ids], rtol=1e-12, atol=1e-14 * scale)
    # float32 map tensors: the compiled path projects in float64 too, so it is nearer the
    # float64 blocks than the torch path in float32 (measured 6e-5 against 1.5e-4 of the
    # largest block here, 8e-6 against 6e-4 from the first pose)
    err = {b: np.abs(position_information(plant_map, cam, T, noise, background=bg, t_min=t_min,
                                          backend=b) - ref).max() for b in ('numba', 'torch')}
    assert err['numba'] < 2e-4 * scale and err['numba'] <= err['torch']


def test_compiled_moments_hand_big_views_to_the_torch_bands(plant_map, monkeypatch):
    """More box pairs than max_pairs: the kernel declines and the torch bands, which bound
    the memory, sum the view; the blocks are the same."""
    pytest.importorskip('numba')
    import semsafe_ros.render.information as info
    cam = PinholeCamera.primesense(80, 60)
    T = look_at([0.0, -0.3, -1.6], [0.0, 0.0, 0.0], up=[0, -1, 0])
    ref = position_information(plant_map, cam, T, dtype=F64, backend='numba')
    bands = []
    real = info.band_pairs
    monkeypatch.setattr(info, 'band_pairs', lambda *a, **k: bands.append(a[1:3]) or real(*a, **k))
    small = position_information(plant_map, cam, T, dtype=F64, backend='numba', max_pairs=20_000)
    assert len(bands) > 1
    assert np.allclose(small, ref, rtol=1e-9, atol=1e-10 * np.abs(ref).max())
    with pytest.raises(ValueError, match='backend'):
        position_information(plant_map, cam, T, backend='cuda')


def test_compiled_projection_is_splat_project(plant_map):
    """information_kernels.project against splat.project, float64: the same Gaussians kept
    (culled behind, beside and beyond the view, faint ones, boxes off the image), in the
    same depth order, with the same centres, conics, covariances and boxes. (The blocks
    from the compiled projection, moments and world_blocks are checked against the torch
    path above.)"""
    ik = pytest.importorskip('semsafe_ros.render.information_kernels')
    from semsafe_ros.render.information import _project_compiled
    from semsafe_ros.render.splat import project
    cam = PinholeCamera.primesense(80, 60)
    ts = map_tensors(plant_map, 'cpu', F64)
    ts['opacity'] = ts['opacity'].clone()
    ts['opacity'][::5] = 1e-3   # below ALPHA_MIN: culled
    for eye, near, far in (([0.0, -0.3, -1.6], 0.05, 50.0), ([0.3, 0.0, -0.2], 0.3, 0.9)):
        T = look_at(eye, [0.0, 0.0, 0.0], up=[0, -1, 0])
        ref = project(*(ts[k] for k in ('means', 'quats', 'log_scales', 'opacity', 'colors')),
                      cam, T, near, far, blur=0.5)
        got = dict(zip(('ids', 'pc', 'mean2d', 'conic', 'cov_cam', 'box', 'R'),
                       _project_compiled(ik, ts, cam, T, near, far, blur=0.5)))
        assert 0 < len(got['ids']) < len(plant_map)
        assert np.array_equal(got['ids'], ref.ids.numpy())
        assert np.array_equal(got['box'], ref.box.numpy())
        for name in ('pc', 'mean2d', 'conic', 'cov_cam', 'R'):
            b = getattr(ref, name).numpy()
            assert np.allclose(got[name], b, rtol=1e-10, atol=1e-12 * np.abs(b).max()), name
    with pytest.raises(ValueError, match='near'):
        _project_compiled(ik, ts, cam, T, 1.0, 0.5)


def test_information_warm_up_leaves_nothing_to_compile(plant_map):
    """compile_kernels (scripts/setup.sh, the mapper node at start-up) compiles the one
    signature real views use, float32 or float64 map tensors alike."""
    ik = pytest.importorskip('semsafe_ros.render.information_kernels')
    ik.compile_kernels()
    before = tuple(set(f.signatures) for f in (ik.moments, ik.project, ik.world_blocks))
    assert all(before)
    cam = PinholeCamera.primesense(80, 60)
    T = look_at([0.0, -0.3, -1.6], [0.0, 0.0, 0.0], up=[0, -1, 0])
    for dt in (torch.float32, F64):
        position_information(plant_map.subset(np.arange(5000)), cam, T, dtype=dt)
    assert tuple(set(f.signatures) for f in (ik.moments, ik.project, ik.world_blocks)) == before
