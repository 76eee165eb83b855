"""Renderer: camera model, compositing against a dense reference, gradients, real and synthetic scenes."""
import math

import numpy as np
import pytest
import torch

from semsafe_ros.map import GaussianMap
from semsafe_ros.render import (PinholeCamera, check_pose, look_at, map_tensors, parse_pose,
                                pixel_contributions, render, render_map)
from semsafe_ros.render.splat import ALPHA_MAX, ALPHA_MIN, T_MIN, quat_to_rotmat
from semsafe_ros.render.synthetic import plane_map, room_map, stacked_planes

F64 = torch.float64


pytestmark = pytest.mark.usefixtures('one_torch_thread')


def random_scene(n=8, seed=0, dtype=F64, z=2.0, spread=0.2, scale=(0.05, 0.2)):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * spread + torch.tensor([0, 0, z], dtype=dtype)
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    ls = torch.log(torch.rand(n, 3, generator=g, dtype=dtype) * (scale[1] - scale[0]) + scale[0])
    op = torch.rand(n, generator=g, dtype=dtype) * 0.6 + 0.35
    col = torch.rand(n, 3, generator=g, dtype=dtype)
    return means, quats, ls, op, col


def dense_reference(means, quats, ls, op, col, cam, T, bg, blur=0.3, t_min=0.0):
    """Independent dense renderer: every pixel against every Gaussian, explicit cumprod
    (pairs behind transmittance t_min are not composited: 3DGS's early termination)."""
    T = torch.as_tensor(T, dtype=means.dtype)
    R, t = T[:3, :3], T[:3, 3]
    pc = (means - t) @ R
    order = torch.argsort(pc[:, 2])
    pc, quats, ls, op, col = pc[order], quats[order], ls[order], op[order], col[order]
    Rg = R.T @ quat_to_rotmat(quats)
    cov = Rg @ torch.diag_embed(torch.exp(2 * ls)) @ Rg.transpose(1, 2)
    x, y, z = pc.unbind(1)
    J = torch.zeros(len(z), 2, 3, dtype=means.dtype)
    J[:, 0, 0], J[:, 0, 2] = cam.fx / z, -cam.fx * x / z ** 2
    J[:, 1, 1], J[:, 1, 2] = cam.fy / z, -cam.fy * y / z ** 2
    c2 = J @ cov @ J.transpose(1, 2) + blur * torch.eye(2, dtype=means.dtype)
    Q = torch.linalg.inv(c2)
    m2 = torch.stack([cam.fx * x / z + cam.cx, cam.fy * y / z + cam.cy], 1)
    v, u = torch.meshgrid(torch.arange(cam.height), torch.arange(cam.width), indexing='ij')
    pix = torch.stack([u.reshape(-1), v.reshape(-1)], 1).to(means.dtype)
    d = pix[:, None, :] - m2[None]
    q = torch.einsum('pni,nij,pnj->pn', d, Q, d)
    a = (op[None] * torch.exp(-0.5 * q)).clamp(max=ALPHA_MAX)
    a = torch.where(a >= ALPHA_MIN, a, torch.zeros_like(a))
    Tr = torch.cumprod(torch.cat([torch.ones_like(a[:, :1]), 1 - a[:, :-1]], 1), 1)
    w = Tr * a * (Tr >= t_min)
    A = w.sum(1)
    C = w @ col + (1 - A)[:, None] * bg
    D = torch.where(A > 1e-10, (w @ z) / A.clamp_min(1e-10), torch.zeros_like(A))
    return C.view(cam.height, cam.width, 3), D.view(cam.height, cam.width), A.view(cam.height, cam.width)


# ---------------------------------------------------------------------------
# camera
# ---------------------------------------------------------------------------
def test_camera_parsing_and_scaling():
    cam = PinholeCamera.from_intrinsics_string('525,525,319.5,239.5', 640, 480)
    assert (cam.fx, cam.cy, cam.width) == (525.0, 239.5, 640)
    low = cam.scaled(80, 60)
    assert low.width == 80 and low.height == 60
    assert np.allclose(low.fov(), cam.fov(), atol=1e-12)
    assert low.cx == pytest.approx(39.5) and low.fx == pytest.approx(65.625)
    assert PinholeCamera.primesense(160, 120) == cam.scaled(160, 120)
    for bad in ('525,525,319.5', 'a,b,c,d', ''):
        with pytest.raises(ValueError, match='fx,fy,cx,cy'):
            PinholeCamera.from_intrinsics_string(bad, 640, 480)
    with pytest.raises(ValueError):
        PinholeCamera(-1, 1, 0, 0, 10, 10)
    with pytest.raises(ValueError):
        PinholeCamera(1, 1, 0, 0, 0, 10)
    with pytest.raises(ValueError):
        PinholeCamera(float('nan'), 1, 0, 0, 10, 10)


def test_backproject_inverts_projection():
    cam = PinholeCamera.primesense(64, 48)
    depth = np.full((48, 64), 2.0)
    P = cam.backproject(depth)
    assert np.allclose(cam.fx * P[..., 0] / P[..., 2] + cam.cx, np.arange(64)[None])
    assert np.allclose(cam.fy * P[..., 1] / P[..., 2] + cam.cy, np.arange(48)[:, None])


def test_look_at_and_pose_parsing(tmp_path):
    T = look_at([0, 0, 0], [1, 0, 0], up=[0, 0, 1])
    assert np.allclose(T[:3, 2], [1, 0, 0])      # optical axis forward
    assert np.allclose(T[:3, 1], [0, 0, -1])     # image down = world down
    assert np.allclose(T[:3, 0], [0, -1, 0])     # image right
    check_pose(T)
    f = tmp_path / 'p.txt'
    np.savetxt(f, T)
    assert np.allclose(parse_pose(str(f)), T)
    assert np.allclose(parse_pose(','.join(map(str, T.ravel()))), T)
    P = parse_pose('1,2,3,1,0,0,0')
    assert np.allclose(P[:3, 3], [1, 2, 3]) and np.allclose(P[:3, :3], np.eye(3))
    with pytest.raises(ValueError):
        parse_pose('1,2,3')
    with pytest.raises(ValueError):
        check_pose(np.diag([1.0, 1.0, -1.0, 1.0]))


# ---------------------------------------------------------------------------
# compositing
# ---------------------------------------------------------------------------
def test_single_gaussian_centre_pixel_exact():
    cam = PinholeCamera(50, 50, 10, 8, 21, 17)
    means = torch.tensor([[0.0, 0.0, 3.0]], dtype=F64)
    quats = torch.tensor([[1.0, 0, 0, 0]], dtype=F64)
    ls = torch.log(torch.full((1, 3), 0.05, dtype=F64))
    op = torch.tensor([0.7], dtype=F64)
    col = torch.tensor([[1.0, 0.5, 0.0]], dtype=F64)
    bg = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    r = render(means, quats, ls, op, col, cam, np.eye(4), background=bg)
    assert r.alpha[8, 10].item() == pytest.approx(0.7, abs=1e-12)
    assert r.depth[8, 10].item() == pytest.approx(3.0, abs=1e-12)
    assert torch.allclose(r.color[8, 10], 0.7 * col[0] + 0.3 * bg)
    # 2D std = sqrt((fx s / z)^2 + 0.3) px: check the Gaussian falloff one pixel right
    var = (50 * 0.05 / 3.0) ** 2 + 0.3
    assert r.alpha[8, 11].item() == pytest.approx(0.7 * math.exp(-0.5 / var), rel=1e-9)
    assert r.ids.tolist() == [0] and r.weights.item() == pytest.approx(r.alpha.sum().item())


@pytest.mark.parametrize('max_pairs', [10_000_000, 50])
@pytest.mark.parametrize('t_min', [0.0, T_MIN, 0.05])
def test_matches_dense_reference(max_pairs, t_min):
    cam = PinholeCamera(30, 30, 15.5, 11.5, 32, 24)
    scene = random_scene(n=20, seed=3)
    T = look_at([0.3, -0.2, 0.0], [0, 0, 2.0], up=[0, -1, 0])
    bg = torch.tensor([0.1, 0.2, 0.3], dtype=F64)
    r = render(*scene, cam, T, background=bg, max_pairs=max_pairs, t_min=t_min)
    C, D, A = dense_reference(*scene, cam, T, bg, t_min=t_min)
    assert r.alpha.max() > 0.5
    assert torch.allclose(r.alpha, A, atol=1e-12)
    assert torch.allclose(r.color, C, atol=1e-12)
    assert torch.allclose(r.depth, D, atol=1e-10)


def test_early_termination_error_is_bounded_by_t_min():
    # a stack of opaque layers: most pairs lie behind T < 1e-4, and dropping them changes
    # each pixel's silhouette and colour by at most t_min (depth by t_min * depth range / A)
    scene, plane = stacked_planes()
    cam = PinholeCamera.primesense(64, 48)
    T = look_at([0.05, 0.0, 0.0], [0, 0, 2.0], up=[0, -1, 0])
    full = render_map(scene, cam, T, dtype=F64, t_min=0.0)
    cut = render_map(scene, cam, T, dtype=F64)
    assert cut.num_pairs < 0.7 * full.num_pairs          # termination drops many pairs here
    assert (full.alpha - cut.alpha).max() <= T_MIN and (full.alpha >= cut.alpha).all()
    assert (full.color - cut.color).abs().max() <= T_MIN
    has = cut.alpha > 0.5
    assert (full.depth - cut.depth)[has].abs().max() <= T_MIN * 0.5 / 0.5   # range 0.5 m, A > 0.5
    with pytest.raises(ValueError, match='t_min'):
        render_map(scene, cam, T, t_min=1.0)


def test_occlusion_independent_of_input_order():
    cam = PinholeCamera(40, 40, 8, 8, 17, 17)
    means = torch.tensor([[0, 0, 2.0], [0, 0, 1.0]], dtype=F64)  # back (blue) listed first
    quats = torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=F64)
    ls = torch.log(torch.full((2, 3), 0.1, dtype=F64))
    op = torch.tensor([0.9, 0.6], dtype=F64)
    col = torch.tensor([[0, 0, 1.0], [1.0, 0, 0]], dtype=F64)
    for perm in ([0, 1], [1, 0]):
        r = render(means[perm], quats[perm], ls[perm], op[perm], col[perm], cam, np.eye(4))
        c = r.color[8, 8]
        assert c[0].item() == pytest.approx(0.6, abs=1e-12)            # front red: alpha 0.6
        assert c[2].item() == pytest.approx(0.4 * 0.9, abs=1e-12)      # blue through 1 - 0.6
        assert r.depth[8, 8].item() == pytest.approx((0.6 * 1 + 0.36 * 2) / 0.96, abs=1e-12)


def test_cull_behind_and_beyond():
    cam = PinholeCamera(40, 40, 8, 8, 17, 17)
    means = torch.tensor([[0, 0, -2.0], [0, 0, 0.01], [0, 0, 80.0], [50.0, 0, 2.0]], dtype=F64)
    n = means.shape[0]
    r = render(means, torch.tensor([[1.0, 0, 0, 0]] * n, dtype=F64),
               torch.log(torch.full((n, 3), 0.05, dtype=F64)), torch.full((n,), 0.9, dtype=F64),
               torch.ones(n, 3, dtype=F64), cam, np.eye(4))
    assert r.alpha.abs().max() == 0 and r.ids.numel() == 0 and r.num_pairs == 0
    assert r.depth.abs().max() == 0


def test_empty_and_bad_inputs():
    cam = PinholeCamera(40, 40, 8, 8, 17, 17)
    r = render_map(GaussianMap.empty(), cam, np.eye(4))
    assert r.color.shape == (17, 17, 3) and float(r.alpha.sum()) == 0.0
    scene = list(random_scene(n=4))
    bad = [s.clone() for s in scene]
    bad[0][1, 2] = float('nan')
    with pytest.raises(ValueError, match='means'):
        render(*bad, cam, np.eye(4))
    with pytest.raises(ValueError, match='shape'):
        render(scene[0][:, :2], *scene[1:], cam, np.eye(4))
    with pytest.raises(ValueError, match='4x4'):
        render(*scene, cam, np.eye(3))
    T = np.eye(4)
    T[0, 3] = np.inf
    with pytest.raises(ValueError, match='non-finite'):
        render(*scene, cam, T)
    with pytest.raises(ValueError, match='near'):
        render(*scene, cam, np.eye(4), near=2.0, far=1.0)


# ---------------------------------------------------------------------------
# gradients
# ---------------------------------------------------------------------------
def _small():
    cam = PinholeCamera(14, 14, 5.5, 4.5, 12, 10)
    scene = random_scene(n=4, seed=5, spread=0.15, scale=(0.08, 0.2))
    return cam, scene


def test_gradcheck_gaussian_parameters():
    cam, scene = _small()
    T = look_at([0.1, 0.05, 0.0], [0, 0, 2.0], up=[0, -1, 0])
    bg = torch.tensor([0.3, 0.1, 0.2], dtype=F64)

    def f(*params):
        r = render(*params, cam, T, background=bg)
        return r.color, r.depth, r.alpha
    inputs = tuple(s.clone().requires_grad_(True) for s in scene)
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True)


def se3(xi):
    """Pose from a 6-vector (translation, rotation vector) via the matrix exponential."""
    W = torch.zeros(4, 4, dtype=xi.dtype)
    wx, wy, wz = xi[3], xi[4], xi[5]
    W[0, 1], W[0, 2], W[1, 2] = -wz, wy, -wx
    W[1, 0], W[2, 0], W[2, 1] = wz, -wy, wx
    W[:3, 3] = xi[:3]
    return torch.matrix_exp(W)


def test_gradcheck_pose():
    cam, scene = _small()
    T0 = torch.as_tensor(look_at([0.1, 0.05, 0.0], [0, 0, 2.0], up=[0, -1, 0]))

    def f(xi):
        r = render(*scene, cam, T0 @ se3(xi))
        return r.color, r.depth
    xi = torch.zeros(6, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(f, (xi,), eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True)
    # and the pose gradient is not trivially zero
    r = render(*scene, cam, T0 @ se3(xi))
    (g,) = torch.autograd.grad(r.depth.sum(), xi)
    assert g.abs().max() > 1e-3


# ---------------------------------------------------------------------------
# synthetic surfaces (ICL-like) and the real splat
# ---------------------------------------------------------------------------
def _wall(tilt, size, spacing):
    n = np.array([0.0, -tilt, -1.0]); n /= np.linalg.norm(n)
    u = np.cross(n, [1.0, 0, 0]); u /= np.linalg.norm(u)
    return n, plane_map([0, 0, 2.0], u, np.cross(n, u), size, size, spacing=spacing, thickness=1e-3)


def _plane_depth_error(tilt, size, spacing, cam):
    n, wall = _wall(tilt, size, spacing)
    r = render_map(wall, cam, np.eye(4), dtype=torch.float64)
    a, d = r.alpha.numpy(), r.depth.numpy()
    vv, uu = np.mgrid[0:cam.height, 0:cam.width]
    rays = np.stack([(uu - cam.cx) / cam.fx, (vv - cam.cy) / cam.fy, np.ones_like(uu, float)], -1)
    z_true = (n @ [0, 0, 2.0]) / (rays @ n)   # exact depth of the plane along each pixel ray
    ok = a > 0.99
    return ok, d[ok] - z_true[ok]


def test_plane_depth_matches_ray_intersection():
    # a frontal wall of surface-aligned Gaussians 2 m away renders at exactly 2 m
    ok, err = _plane_depth_error(0.0, 3.0, 0.02, PinholeCamera.primesense(80, 60))
    assert ok.mean() > 0.99 and np.abs(err).max() < 1e-9
    # tilted by 17 deg: expected depth is biased toward the camera by the front-to-back order,
    # by a fraction of (pixel footprint x slope): about 1 cm at 80x60, 2 mm at 320x240
    ok, err = _plane_depth_error(0.3, 3.0, 0.02, PinholeCamera.primesense(80, 60))
    assert ok.mean() > 0.95 and np.all(err < 1e-4) and np.median(np.abs(err)) < 0.012
    ok, err = _plane_depth_error(0.3, 0.7, 0.005, PinholeCamera.primesense(320, 240))
    assert ok.sum() > 5_000 and np.median(np.abs(err)) < 3e-3 and np.abs(err).max() < 5e-3


def test_room_render_full_coverage_and_depth_range():
    room = room_map(target_gaussians=30_000)
    cam = PinholeCamera.primesense(160, 120)
    T = look_at([0.5, 0.5, 1.5], [4.0, 3.5, 1.0], up=[0, 0, 1])
    r = render_map(room, cam, T)
    a, d = r.alpha.numpy(), r.depth.numpy()
    assert (a > 0.9).mean() > 0.98                  # inside a closed room everything is a surface
    diag = np.linalg.norm([5.0, 4.0, 2.6])
    assert d[a > 0.9].min() > 0.2 and d[a > 0.9].max() < diag
    assert r.color.min() >= 0 and r.color.max() <= 1.0 + 1e-6
    # visibility is depth-tested: Gaussians behind the camera or occluded score 0
    vis = r.visibility(len(room)).numpy()
    behind = (room.means - T[:3, 3]) @ T[:3, 2] < 0
    assert vis[behind].max() == 0 and (vis > 0).sum() < len(room)


def test_plant_render(plant_map):
    # the plant stands along -y (image up); view it from 1.5 units away along +z
    lo, hi = plant_map.bounds()
    c = 0.5 * (lo + hi)
    T = look_at(c + [0, 0, 1.5], c, up=[0, -1, 0])
    cam = PinholeCamera.primesense(80, 60)
    r = render_map(plant_map, cam, T)
    a, d = r.alpha.numpy(), r.depth.numpy()
    # the plant's projected bounding box (its centre at the image centre) is well covered
    half = 0.5 * (hi - lo)
    box_u = cam.fx * half[0] / (1.5 - half[2])
    box_v = cam.fy * half[1] / (1.5 - half[2])
    inside = ((np.abs(np.arange(80) - cam.cx)[None] < box_u)
              & (np.abs(np.arange(60) - cam.cy)[:, None] < box_v))
    assert (a[inside] > 0.5).mean() > 0.25
    assert (a[~inside] > 0.5).mean() < 0.02        # nothing solid outside the plant
    # depth of the solid pixels lies within the plant's depth extent seen from the camera
    solid = d[a > 0.5]
    assert np.percentile(solid, 2) > 1.5 - half[2] - 0.05 and np.percentile(solid, 98) < 1.5 + half[2] + 0.05
    # low resolution sees the same silhouette as a higher one
    hi_r = render_map(plant_map, cam.scaled(160, 120), T)
    a_hi = hi_r.alpha.numpy().reshape(60, 2, 80, 2).mean(axis=(1, 3))
    assert np.abs(a_hi - a).mean() < 0.03


def test_pixel_contributions_sum_to_alpha():
    room = room_map(target_gaussians=5_000)
    cam = PinholeCamera.primesense(40, 30)
    T = look_at([0.5, 0.5, 1.5], [4.0, 3.5, 1.0], up=[0, 0, 1])
    g, p, w = pixel_contributions(room, cam, T, dtype=torch.float64)
    r = render_map(room, cam, T, dtype=torch.float64)
    assert g.min() >= 0 and g.max() < len(room) and p.max() < cam.num_pixels
    alpha = np.bincount(p, weights=w, minlength=cam.num_pixels)
    assert np.allclose(alpha, r.alpha.numpy().ravel(), atol=1e-9)
    vis = np.bincount(g, weights=w, minlength=len(room))
    assert np.allclose(vis, r.visibility(len(room)).numpy(), atol=1e-9)


def test_map_tensors_roundtrip(plant_map):
    ts = map_tensors(plant_map.subset(np.arange(100)), device='cpu', dtype=torch.float64)
    assert torch.allclose(ts['opacity'], torch.from_numpy(plant_map.opacity[:100]))
    bad = plant_map.subset(np.arange(10)).copy()
    bad.means[3, 0] = np.nan
    with pytest.raises(ValueError, match='non-finite'):
        render_map(bad, PinholeCamera.primesense(40, 30), np.eye(4))


def _icl_frame(icl_dir, i):
    from PIL import Image
    lines = (icl_dir / 'trajectory.log').read_text().split('\n')
    T = np.array([[float(v) for v in lines[5 * i + 1 + r].split()] for r in range(4)])
    depth = np.asarray(Image.open(icl_dir / 'depth' / f'{i:05d}.png'), dtype=np.float64) / 1000.0
    return T, depth


def test_icl_real_depth_round_trip(icl_dir):
    """Surface Gaussians back-projected from a real ICL depth frame render that depth again from
    the same pose, and the next frames' real depth from their own poses (intrinsics, pose and
    optical-frame conventions all agree with the data)."""
    from semsafe_ros.map.gaussians import GaussianMap
    full = PinholeCamera.primesense(640, 480)
    T0, d0 = _icl_frame(icl_dir, 0)
    s = 4
    P = full.backproject(d0)[1::s, 1::s].reshape(-1, 3)
    z = P[:, 2]
    ok = z > 0.1
    Pw = P[ok] @ T0[:3, :3].T + T0[:3, 3]
    r = 0.6 * s * z[ok] / full.fx            # footprint of one sample
    gm = GaussianMap(means=Pw, quats=np.tile([1.0, 0, 0, 0], (len(Pw), 1)),
                     log_scales=np.log(np.repeat(r[:, None], 3, 1)),
                     opacity_logits=np.full(len(Pw), 4.0), f_dc=np.zeros((len(Pw), 3)))
    cam = full.scaled(160, 120)
    for i, tol in ((0, 0.015), (10, 0.015)):   # measured: 9 mm, 8 mm (slopes, edges)
        T, d = _icl_frame(icl_dir, i)
        rr = render_map(gm, cam, T)
        a, dr = rr.alpha.numpy(), rr.depth.numpy()
        # the low-res pixel centre (u, v) is full-res (4u + 1.5, 4v + 1.5): compare with the
        # mean of the 2x2 real pixels around it
        dd = d.reshape(120, 4, 160, 4)[:, 1:3, :, 1:3]
        valid = (dd > 0).all(axis=(1, 3))
        dm = dd.mean(axis=(1, 3))
        cov = (a > 0.5) & valid
        assert cov.sum() > 0.6 * valid.sum()
        assert np.median(np.abs(dr[cov] - dm[cov])) < tol, i
