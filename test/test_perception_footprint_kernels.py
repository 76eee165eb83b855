"""The compiled (numba) kernels of the footprint model (render/footprint_kernels.py) give
the values of the torch reference: the buffer, the occlusion factors, the blocks, I and its
pose gradient, float64, on a subset of the real splat and on the synthetic room (with a
background colour and each noise term alone), plus the backend switch."""
import math

import numpy as np
import pytest

from semsafe_ros.perception.agreement import random_poses
from semsafe_ros.perception.pose import CameraMount, camera_to_world
from semsafe_ros.render.camera import PinholeCamera
from semsafe_ros.render.footprint import FootprintModel, FootprintParams
from semsafe_ros.render.information import SensorNoise
from semsafe_ros.render.splat import map_tensors
from semsafe_ros.render.synthetic import room_map

torch = pytest.importorskip('torch')
pytest.importorskip('numba')
pytestmark = pytest.mark.usefixtures('one_torch_thread')
CAM = PinholeCamera.primesense().scaled(80, 60)
RTOL = 1e-9


def _models(g, **kw):
    # every sample kept (the torch reference drops no hidden one): the same values
    kw.setdefault('hidden_tau', math.inf)
    ts = map_tensors(g, 'cpu', torch.float64)
    return (FootprintModel(ts, FootprintParams(backend='torch', reuse_px=0.0, **kw)),
            FootprintModel(ts, FootprintParams(backend='numba', reuse_px=0.0, **kw)))


def _close(a, b, rtol=RTOL):
    """|a - b| <= rtol max |a| (relative to the largest entry: the blocks span decades)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape
    assert np.abs(a - b).max() <= rtol * max(np.abs(a).max(), 1e-300), np.abs(a - b).max()


def _compare(g, poses, ids, noise, background=None):
    mt, mn = _models(g)
    assert mt._nb is None and mn._nb is not None
    w = np.tile([1.0, 0.0, 0.0, 1.0, 0.0, 1.0], (len(ids), 1))
    seen = 0
    for pose in poses:
        T0 = camera_to_world(pose, CameraMount())
        Ht, dt_ = mt.information(T0, ids, CAM, noise, background=background)
        Hn, dn = mn.information(T0, ids, CAM, noise, background=background)
        assert dt_ == dn
        if dt_['visible'] == 0:
            continue
        seen += 1
        _close(Ht.numpy(), Hn.numpy())
        out = []
        for m in (mt, mn):
            T = torch.tensor(T0, requires_grad=True)
            u, _ = m.utility(T, ids, w, CAM, noise, background=background)
            (gr,) = torch.autograd.grad(u, T)
            out.append((float(u.detach()), gr.numpy()))
        assert out[0][0] > 0
        assert abs(out[0][0] - out[1][0]) <= RTOL * abs(out[0][0])
        _close(out[0][1], out[1][1])
    return seen


def test_numba_equals_torch_on_the_plant(plant_map):
    g = plant_map.subset(np.random.default_rng(0).permutation(len(plant_map))[:30000])
    c = 0.5 * np.add(*g.bounds())
    ids = np.flatnonzero((np.linalg.norm(g.means - c, axis=1) < 0.25) & (g.opacity >= 0.05))
    assert len(ids) > 2000
    assert _compare(g, random_poses(c, 4, seed=3), ids, SensorNoise()) == 4


@pytest.mark.parametrize('noise', [SensorNoise(), SensorNoise(use_depth=False),
                                   SensorNoise(use_color=False, depth_alpha_min=0.2)],
                         ids=['both', 'colour', 'depth'])
def test_numba_equals_torch_in_the_room(noise):
    g = room_map(20000, seed=1)
    ids = np.flatnonzero(np.random.default_rng(2).random(len(g)) < 0.3)
    poses = np.array([[0.5, 2.0, 1.2, 0.0], [1.0, 1.5, 1.0, 0.6], [2.0, 2.5, 1.4, -2.0]])
    assert _compare(g, poses, ids, noise, background=(0.2, 0.5, 0.9)) >= 2


def test_numba_buffer_equals_torch_buffer():
    g = room_map(20000, seed=1)
    mt, mn = _models(g)
    T = torch.as_tensor(camera_to_world(np.array([0.5, 2.0, 1.2, 0.0]), CameraMount()))
    R, t = T[:3, :3], T[:3, 3]
    needed = torch.zeros(80 * 60, dtype=torch.bool)
    needed[torch.as_tensor(np.random.default_rng(0).choice(80 * 60, 900, replace=False))] = True
    bt = mt.buffer(R, t, CAM, 0.05, 50.0, background=(0.1, 0.2, 0.3), depth_range=(1.0, 5.0),
                   needed=needed)
    bn = mn.buffer(R, t, CAM, 0.05, 50.0, background=(0.1, 0.2, 0.3), depth_range=(1.0, 5.0),
                   needed=needed)
    for k in ('bins', 'npix', 'rendered', 'lz0', 'scale'):
        assert bt[k] == bn[k]
    assert bt['rendered'] > 1000
    assert torch.equal(bt['compact'], bn['compact'])
    # the scattered channels, then the composites behind each bin: divided by the
    # transmittance past the bin, which amplifies the rounding of a different summation
    # order where that is tiny (T^2 past it < e^-20: 1e-4 there, weighted by T^2 in K)
    _close(bt['vol'][:8].numpy(), bn['vol'][:8].numpy(), 1e-12)
    lit = (bt['vol'][0] + bt['vol'][2]).numpy() < 20.0
    assert lit.mean() > 0.3
    # (the composites are O(1): silhouette, depth, colour; nothing behind gives a residual
    # sum - cumsum of ~1e-16 / e^-10 in torch and 0 here)
    np.testing.assert_allclose(bn['vol'][8:].numpy()[:, lit], bt['vol'][8:].numpy()[:, lit],
                               rtol=1e-9, atol=1e-8)
    _close(bt['pix'].numpy(), bn['pix'].numpy(), 1e-12)


def test_backend_switch_without_numba(monkeypatch):
    # numba missing: 'auto' runs torch, 'numba' says what is missing
    import semsafe_ros.render.footprint as fp
    monkeypatch.setattr(fp, '_KERNELS', [None])
    ts = map_tensors(room_map(2000, seed=1), 'cpu', torch.float64)
    assert FootprintModel(ts)._nb is None
    with pytest.raises(ImportError, match='numba'):
        FootprintModel(ts, FootprintParams(backend='numba'))


def test_backend_switch():
    g = room_map(5000, seed=1)
    ts = map_tensors(g, 'cpu', torch.float64)
    assert FootprintModel(ts).params.backend == 'auto'
    assert FootprintModel(ts)._nb is not None          # numba imports here
    assert FootprintModel(ts, FootprintParams(backend='torch'))._nb is None
    with pytest.raises(ValueError):
        FootprintParams(backend='cuda')
    # a noise model with its own depth sigma: the torch factors (on the compiled buffer)

    class Flat(SensorNoise):
        def depth_sigma(self, z):
            return 0.01 + 0.0 * z
    ids = np.arange(0, len(g), 3)
    T = camera_to_world(np.array([0.5, 2.0, 1.2, 0.0]), CameraMount())
    mt, mn = _models(g)
    Ht, _ = mt.information(T, ids, CAM, Flat())
    Hn, _ = mn.information(T, ids, CAM, Flat())
    Hd, _ = mt.information(T, ids, CAM, SensorNoise())
    assert np.abs(Ht.numpy() - Hd.numpy()).max() > 1e-3 * np.abs(Hd.numpy()).max()
    _close(Ht.numpy(), Hn.numpy())


def test_float32_maps_agree_to_float32_rounding(plant_map):
    # the kernels compute in float64 on float32 maps; torch in float32 (its cumulative sums
    # over the depth bins round at ~1e-7 of the total): I within 1e-2
    g = plant_map.subset(np.random.default_rng(0).permutation(len(plant_map))[:20000])
    c = 0.5 * np.add(*g.bounds())
    ids = np.flatnonzero(np.linalg.norm(g.means - c, axis=1) < 0.25)
    ts = map_tensors(g, 'cpu', torch.float32)
    w = torch.ones(len(ids), 6, dtype=torch.float32)
    T = camera_to_world(random_poses(c, 1, seed=3)[0], CameraMount())
    vals = [float(FootprintModel(ts, FootprintParams(backend=b)).utility(T, ids, w, CAM,
                                                                         SensorNoise())[0])
            for b in ('torch', 'numba')]
    assert vals[0] > 0 and abs(vals[0] - vals[1]) <= 1e-2 * vals[0]


def _weights(n, seed=0):
    w = np.random.default_rng(seed).uniform(0.5, 2.0, (n, 6))
    w[:, [1, 2, 4]] *= 0.1
    return w


@pytest.mark.parametrize('backend', ['numba', 'torch'])
def test_utility_grad_equals_autograd_through_utility(backend, plant_map):
    # the compiled value + forward-mode derivative (no autograd) against autograd through
    # utility() (torch reference buffer and factors), float64: w.r.t. every entry of the
    # 4x4, and along the robot pose's tangents as PerceptionUtility uses it
    from semsafe_ros.perception.pose import camera_pose_jacobian
    g = plant_map.subset(np.random.default_rng(1).permutation(len(plant_map))[:30000])
    c = 0.5 * np.add(*g.bounds())
    ids = np.flatnonzero(np.linalg.norm(g.means - c, axis=1) < 0.25)
    ts = map_tensors(g, 'cpu', torch.float64)
    ref = FootprintModel(ts, FootprintParams(backend='torch', reuse_px=0.0))
    m = FootprintModel(ts, FootprintParams(backend=backend, reuse_px=0.0))
    w = _weights(len(ids))
    for pose in random_poses(c, 3, seed=5):
        T0 = camera_to_world(pose, CameraMount())
        T = torch.tensor(T0, requires_grad=True)
        u, d0 = ref.utility(T, ids, torch.as_tensor(w), CAM, SensorNoise(),
                            background=(0.1, 0.2, 0.3))
        (G,) = torch.autograd.grad(u, T)
        v, Gn, d1 = m.utility_grad(T0, ids, w, CAM, SensorNoise(), background=(0.1, 0.2, 0.3))
        assert d0 == d1 and d0['visible'] > 500
        assert abs(v - float(u.detach())) <= RTOL * abs(v)
        _close(G.numpy(), Gn)
        J = np.moveaxis(camera_pose_jacobian(pose, CameraMount()), 2, 0)
        v2, gp, _ = m.utility_grad(T0, ids, w, CAM, SensorNoise(), background=(0.1, 0.2, 0.3),
                                   tangents=J)
        assert v2 == v
        _close(np.einsum('ij,kij->k', G.numpy(), J), gp)
    # no masked Gaussian in view: zero value and derivatives
    v, Gn, d = m.utility_grad(camera_to_world(np.array([c[0] + 5, c[1], c[2], 0.0]),
                                              CameraMount()), ids, w, CAM, SensorNoise())
    assert v == 0.0 and not Gn.any() and d['visible'] == 0


def test_utility_grad_matches_central_differences_in_the_room():
    # the forward-mode derivative is the derivative of the value it returns (factors K held:
    # reuse_px large, so the stepped views reuse the centre's factors)
    g = room_map(20000, seed=1)
    ids = np.flatnonzero(np.random.default_rng(2).random(len(g)) < 0.3)
    m = FootprintModel(map_tensors(g, 'cpu', torch.float64),
                       FootprintParams(backend='numba', reuse_px=1e9))
    w = _weights(len(ids))
    T0 = camera_to_world(np.array([1.0, 1.5, 1.0, 0.6]), CameraMount())
    v, G, _ = m.utility_grad(T0, ids, w, CAM, SensorNoise())
    assert v > 0 and m.reused == 0
    h = 1e-6
    for i, j in ((0, 3), (1, 3), (2, 3), (0, 1), (2, 0)):
        E = np.zeros((4, 4))
        E[i, j] = h
        fd = (m.utility_grad(T0 + E, ids, w, CAM, SensorNoise())[0]
              - m.utility_grad(T0 - E, ids, w, CAM, SensorNoise())[0]) / (2 * h)
        assert fd == pytest.approx(G[i, j], rel=1e-5, abs=1e-6 * np.abs(G).max())
    assert m.reused == 10


def test_parallel_kernels_equal_the_serial_ones(plant_map):
    # two threads: the buffer bit for bit (each output row summed in splat order by one
    # thread), the factors K per Gaussian, I and its derivatives to float64 rounding
    g = plant_map.subset(np.random.default_rng(0).permutation(len(plant_map))[:30000])
    c = 0.5 * np.add(*g.bounds())
    ids = np.flatnonzero(np.linalg.norm(g.means - c, axis=1) < 0.25)
    m = FootprintModel(map_tensors(g, 'cpu', torch.float64),
                       FootprintParams(backend='numba', reuse_px=0.0))
    T0 = camera_to_world(random_poses(c, 1, seed=3)[0], CameraMount())
    T = torch.as_tensor(T0)
    w = _weights(len(ids))
    out = []
    for n in (1, 2):
        torch.set_num_threads(n)
        try:
            buf = m.buffer(T[:3, :3], T[:3, 3], CAM, 0.05, 50.0, depth_range=(0.5, 2.0))
            out.append((buf, m.utility_grad(T0, ids, w, CAM, SensorNoise())))
        finally:
            torch.set_num_threads(1)
    (b1, (v1, G1, d1)), (b2, (v2, G2, d2)) = out
    assert b1['rendered'] > 10000 and b1['rendered'] == b2['rendered']
    assert torch.equal(b1['vol'], b2['vol']) and torch.equal(b1['pix'], b2['pix'])
    assert d1 == d2 and abs(v1 - v2) <= 1e-12 * v1
    _close(G1, G2, 1e-12)


def test_hidden_samples_are_dropped_without_changing_I(plant_map):
    # the whole plant seen from outside: past hidden_tau of optical depth the scatter drops
    # samples and the factors skip them (a tenth or more of the bin sums change), yet the
    # factors K, I and its derivatives equal those of every sample kept to float64 rounding
    c = 0.5 * np.add(*plant_map.bounds())
    ids = np.flatnonzero(np.linalg.norm(plant_map.means - c, axis=1) < 0.25)
    ts = map_tensors(plant_map, 'cpu', torch.float64)
    keep, drop = (FootprintModel(ts, FootprintParams(backend='numba', reuse_px=0.0,
                                                     hidden_tau=h))
                  for h in (math.inf, FootprintParams().hidden_tau))
    w = _weights(len(ids))
    for pose in random_poses(c, 2, seed=3):
        T0 = camera_to_world(pose, CameraMount())
        T = torch.as_tensor(T0)
        b_keep, b_drop = (m.buffer(T[:3, :3], T[:3, 3], CAM, 0.05, 50.0, depth_range=(0.3, 3.0))
                          for m in (keep, drop))
        tau_keep, tau_drop = b_keep['vol'][1].numpy(), b_drop['vol'][1].numpy()
        assert (tau_drop <= tau_keep).all()
        assert (tau_drop < tau_keep).sum() > 0.1 * (tau_keep > 0).sum()
        torch.set_num_threads(2)   # the drops are the same on two threads, bit for bit
        try:
            b2 = drop.buffer(T[:3, :3], T[:3, 3], CAM, 0.05, 50.0, depth_range=(0.3, 3.0))
        finally:
            torch.set_num_threads(1)
        assert torch.equal(b2['vol'], b_drop['vol']) and torch.equal(b2['pix'], b_drop['pix'])
        v0, G0, d0 = keep.utility_grad(T0, ids, w, CAM, SensorNoise())
        v1, G1, d1 = drop.utility_grad(T0, ids, w, CAM, SensorNoise())
        assert d0 == d1 and d0['visible'] > 1000 and v0 > 0
        assert abs(v0 - v1) <= 1e-12 * v0
        _close(G0, G1, 1e-12)
        H0, _ = keep.information(T0, ids, CAM, SensorNoise())
        H1, _ = drop.information(T0, ids, CAM, SensorNoise())
        _close(H0.numpy(), H1.numpy(), 1e-12)
    with pytest.raises(ValueError):
        FootprintParams(hidden_tau=0.0)


def test_perception_utility_compiled_gradient_equals_the_torch_autograd_path():
    # PerceptionUtility's default (footprint, autograd): with numba the value and pose
    # gradient come from utility_grad (no autograd graph), else from autograd through
    # utility(); float64, with an accumulated prior
    from semsafe_ros.perception import PerceptionParams, PerceptionUtility
    g = room_map(20000, seed=1)
    rng = np.random.default_rng(3)
    A = rng.normal(size=(len(g), 3, 3))
    g.info = 50.0 * np.einsum('nij,nkj->nik', A, A)
    out = []
    for be in ('numba', 'torch'):
        u = PerceptionUtility(g, params=PerceptionParams(
            dtype='float64', footprint=FootprintParams(backend=be)))
        assert (u.footprint_model()._nb is None) == (be == 'torch')
        out.append([u.evaluate(p) for p in ([0.5, 2.0, 1.2, 0.0], [1.0, 1.5, 1.0, 0.6])])
    for a, b in zip(*out):
        assert a.masked == b.masked > 0 and a.visible == b.visible > 0
        assert a.rendered == b.rendered
        assert a.info == pytest.approx(b.info, rel=1e-9) and a.info > 0
        _close(a.grad_pose, b.grad_pose, 1e-8)


def test_value_only_and_fd_run_compiled_and_equal_the_torch_path():
    # gradient=False and gradient='fd' evaluate I through utility_grad without tangents
    # (no adjoint) with numba: the torch path's values, float64
    from semsafe_ros.perception import PerceptionParams, PerceptionUtility
    g = room_map(20000, seed=1)
    pose = np.array([1.0, 1.5, 1.0, 0.6])
    out = {}
    for be in ('numba', 'torch'):
        u = PerceptionUtility(g, params=PerceptionParams(
            dtype='float64', gradient='fd', footprint=FootprintParams(backend=be,
                                                                      reuse_px=0.0)))
        out[be] = (u.evaluate(pose, gradient=False), u.evaluate(pose))
    (a0, a1), (b0, b1) = out['numba'], out['torch']
    assert a0.info > 0 and a0.info == pytest.approx(b0.info, rel=1e-9)
    assert a0.visible == b0.visible and a0.rendered == b0.rendered
    assert not a0.grad_pose.any()
    _close(a1.grad_pose, b1.grad_pose, 1e-6)
    m = PerceptionUtility(g, params=PerceptionParams(dtype='float64')).footprint_model()
    T = camera_to_world(pose, CameraMount())
    ids = np.arange(0, len(g), 3)
    v0, d0, _ = m.utility_grad(T, ids, np.tile([1.0, 0, 0, 1.0, 0, 1.0], (len(ids), 1)), CAM,
                               SensorNoise(), tangents=np.zeros((0, 4, 4)))
    v1, _, _ = m.utility_grad(T, ids, np.tile([1.0, 0, 0, 1.0, 0, 1.0], (len(ids), 1)), CAM,
                              SensorNoise())
    assert d0.shape == (0,) and v0 == v1 > 0


def test_the_kernels_cheap_erf_and_ratio_are_exact_to_a_few_ulp():
    # the kernels' own erf and (1 - e^-x)/x stand in for libm's (a 4x cheaper erf)
    import math

    from semsafe_ros.render import footprint_kernels as fk
    # erf: dense grid, the table nodes and the mid-points between them, both signs, the tail
    h = 1.0 / fk._ERF_H
    xs = np.concatenate([np.linspace(-7.0, 7.0, 40001), np.arange(0, 6.1, h),
                         np.arange(0, 6.1, h) + 0.5 * h, np.arange(0, 6.1, h) + 0.4999 * h,
                         [-6.0, 6.0, 5.999999, 30.0, -1e300, 1e-300, -0.0]])
    xs = np.concatenate([xs, -xs])
    err = max(abs(fk.erf(float(x)) - math.erf(float(x))) for x in xs)
    assert err <= 2.3e-16, err
    assert math.isnan(fk.erf(float('nan')))
    # (1 - e^-x) / x on both sides of its series' switch at 1/8
    xx = np.concatenate([np.geomspace(1e-300, 700.0, 20001), np.linspace(0.12, 0.13, 1001)])
    rel = max(abs(fk.one_minus_exp_over(float(x)) - (-math.expm1(-x) / x)) / (-math.expm1(-x) / x)
              for x in xx)
    assert rel <= 2e-15, rel
    assert fk.one_minus_exp_over(0.0) == 1.0
