"""The compiled passes of GaussianFusion (mapping/fusion_kernels.py) against the numpy
path: sampling, voxel sums and merge on real ICL frames and on a synthetic room with
invalid depth and depth jumps; the exported shapes on ICL, corner cases and random voxel
statistics."""
import dataclasses

import numpy as np
import pytest

from semsafe_ros.map.gaussians import quat_to_rotmat
from semsafe_ros.mapping.fusion import FusionParams, GaussianFusion

fk = pytest.importorskip('semsafe_ros.mapping.fusion_kernels')


def covariances(g):
    R = quat_to_rotmat(g.quats)
    return np.einsum('nij,nj,nkj->nik', R, np.exp(2 * g.log_scales), R)


def build_both(fusion, state):
    out = {}
    for backend in ('numpy', 'numba'):
        fusion.params = dataclasses.replace(fusion.params, fusion_backend=backend)
        out[backend] = fusion._build(state)
    return out['numpy'], out['numba']


def assert_same_gaussians(ref, got):
    """The same Gaussians: covariances, scales, normals, information and the rest. (Not the
    quaternions one by one: a principal axis at exactly 90 degrees may come out turned by
    180 degrees about the normal, the same Gaussian.)"""
    assert len(ref) == len(got) > 0
    C_ref, C_got = covariances(ref), covariances(got)
    assert np.allclose(C_got, C_ref, rtol=1e-9, atol=1e-12 * np.abs(C_ref).max())
    assert np.allclose(got.log_scales, ref.log_scales, rtol=0, atol=1e-12)
    assert (got.quats[:, 0] >= 0).all()
    assert np.allclose(np.linalg.norm(got.quats, axis=1), 1.0)
    for name in ('means', 'normals', 'info', 'opacity_logits', 'f_dc'):
        assert np.array_equal(getattr(got, name), getattr(ref, name)) \
            or np.allclose(getattr(got, name), getattr(ref, name), rtol=1e-12, atol=0), name


def icl_sequence(icl_dir):
    from semsafe_ros.mapping.frames import RGBDSequence
    return RGBDSequence(str(icl_dir / 'image/*.jpg'), str(icl_dir / 'depth/*.png'),
                        str(icl_dir / 'trajectory.log'))


def assert_same_state(ref, got):
    assert np.array_equal(got.s['keys'], ref.s['keys'])
    for k, v in ref.s.items():
        if v.dtype.kind == 'f':
            assert np.allclose(got.s[k], v, rtol=1e-10, atol=1e-12 * max(np.abs(v).max(), 1.0)), k
        else:
            assert np.array_equal(got.s[k], v), k


def fuse_both(frames, camera, **kw):
    out = []
    for backend in ('numpy', 'numba'):
        f = GaussianFusion(FusionParams(fusion_backend=backend, **kw))
        stats = [f.integrate(rgb, depth, camera, T) for rgb, depth, T in frames]
        out.append((f, [(s.points, s.new, s.updated, s.seen_through, s.pruned) for s in stats]))
    return out


@pytest.mark.parametrize('stride', [4, 3])
def test_icl_fusion_is_the_numpy_fusion(icl_dir, stride):
    """Six ICL frames fused with each backend: the same points, Gaussians created, merged,
    seen through and pruned, and the same fused state."""
    from semsafe_ros.render.camera import PinholeCamera
    seq = icl_sequence(icl_dir)
    frames = [(fr.rgb, fr.depth, fr.cam_to_world) for fr in seq.frames(4)][:6]
    (ref, ref_stats), (got, got_stats) = fuse_both(frames, PinholeCamera.primesense(),
                                                   information=False, pixel_stride=stride)
    assert got_stats == ref_stats
    assert sum(s[2] for s in ref_stats) > 1000   # merges happened
    assert_same_state(ref, got)


def test_invalid_depth_jumps_and_borders_are_the_numpy_sampling():
    """A synthetic room with NaN, zero and out-of-range depth and a box in front of the wall
    (depth jumps: no normal across them), pixel stride 1 (normals up to the image border)."""
    from semsafe_ros.mapping.synthetic import Box, BoxScene, render_view
    from semsafe_ros.render.camera import PinholeCamera, look_at
    cam = PinholeCamera.primesense().scaled(160, 120)
    scene = BoxScene(room=Box((2.5, 2.0, 1.3), (5.0, 4.0, 2.6), class_id=1),
                     boxes=[Box((2.5, 3.0, 1.0), (0.6, 0.6, 0.8), class_id=2)])
    frames = []
    for x in (2.3, 2.5, 2.7):
        T = look_at((x, 1.0, 1.3), (2.5, 4.0, 1.1))
        depth, rgb, _ = render_view(scene, cam, T)
        depth = depth.copy()
        depth[10:30, 20:50] = np.nan
        depth[50:60, :] = 0.0
        depth[:, 150:] = 99.0
        frames.append((rgb, depth, T))
    f = GaussianFusion(FusionParams(pixel_stride=1, information=False))
    D = f._depth_metres(frames[0][1], cam)
    R, t = frames[0][2][:3, :3], frames[0][2][:3, 3]
    ref = f._sample(frames[0][0], D, cam, R, t)
    f.params = dataclasses.replace(f.params, fusion_backend='numba')
    got = f._sample(frames[0][0], D, cam, R, t)
    nok = ref[2]
    assert 0 < nok.sum() < len(nok)   # normals broken at the jumps, the holes and the border
    assert np.array_equal(got[2], nok)
    for a, b in zip(got[:2] + got[3:6], ref[:2] + ref[3:6]):
        assert np.allclose(a, b, rtol=1e-12, atol=1e-12)
    assert np.array_equal(got[6][1], ref[6][1]) and np.array_equal(got[6][0], ref[6][0], equal_nan=True)
    (rf, rs), (gf, gs) = fuse_both(frames, cam, pixel_stride=1, information=False)
    assert gs == rs
    assert_same_state(rf, gf)


@pytest.mark.parametrize('tangent_std', [0.0, 0.015])
def test_icl_exports_are_the_numpy_exports(icl_dir, tangent_std):
    """Fused ICL frames exported whole (with information) and as the information model's
    view snapshot (without): the compiled and the numpy shapes are the same Gaussians."""
    from semsafe_ros.mapping.fusion import map_sequence
    from semsafe_ros.render.camera import PinholeCamera
    seq = icl_sequence(icl_dir)
    cam = PinholeCamera.primesense()
    f, _ = map_sequence(seq, cam, FusionParams(information=True, info_async=False,
                                               tangent_position_std=tangent_std), 3,
                        max_frames=6)
    s = f.s
    weak = np.linalg.norm(s['nsum'], axis=1) < 1e-9 * np.maximum(s['w'], 1e-12)
    assert len(s['keys']) > 5000 and weak.any()   # the eigh normals are covered too
    assert_same_gaussians(*build_both(f, s))
    assert_same_gaussians(*build_both(f, {k: v for k, v in s.items() if k != 'info'}))


def test_corner_cases_and_random_statistics():
    """Normals near +-x (the other tangent seed), isotropic and degenerate spreads (the
    principal angle undefined), negative cross terms, footprints above the cap, and random
    voxel statistics."""
    rng = np.random.default_rng(4)
    n = 4000
    nrm = rng.normal(size=(n, 3))
    nrm[:50] = [1.0, 0.0, 0.0]
    nrm[50:100] = [-0.95, 0.3, 0.1]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    A = rng.normal(size=(n, 3, 3)) * rng.uniform(1e-3, 3e-2, (n, 1, 1))
    m2 = A @ A.transpose(0, 2, 1)
    m2[100:150] = np.eye(3) * 1e-4          # isotropic: rad = 0
    m2[150:200] = 0.0                       # one point: no spread
    m2[200:250] = np.diag([4e-4, 1e-4, 0.0])
    w = rng.uniform(0.5, 50.0, n)
    m2 *= w[:, None, None]
    state = {'keys': np.arange(n), 'w': w, 'mean': rng.normal(size=(n, 3)), 'm2': m2,
             'nsum': nrm * rng.uniform(0.5, 5.0, (n, 1)), 'rgb': rng.uniform(-0.1, 1.1, (n, 3)),
             'foot': rng.uniform(0.0, 0.1, n), 'lo': rng.normal(size=n),
             'hits': np.full(n, 3), 'info': np.tile(np.eye(3) * 10.0, (n, 1, 1))}
    state['nsum'][300:320] = 0.0            # weak normals: eigh of the scatter
    f = GaussianFusion(FusionParams(tangent_position_std=0.02))
    ref, got = build_both(f, state)
    assert_same_gaussians(ref, got)
    assert np.exp(got.log_scales[:, :2]).max() <= f.params.voxel_size * (1 + 1e-12)
    assert not np.allclose(got.info, state['info'])     # the tangent information was added


def test_fusion_backend_is_checked_and_warm_up_leaves_nothing_to_compile():
    """compile_kernels (scripts/setup.sh, the mapper node at start-up) compiles the
    signatures that real frames and exports use."""
    with pytest.raises(ValueError, match='fusion_backend'):
        FusionParams(fusion_backend='cuda')
    fk.compile_kernels()
    kernels = (fk.surface_shapes, fk.sample_points, fk.voxel_sums, fk.merge_voxels)
    before = [set(k.signatures) for k in kernels]
    assert all(before)
    test_corner_cases_and_random_statistics()
    test_invalid_depth_jumps_and_borders_are_the_numpy_sampling()
    assert [set(k.signatures) for k in kernels] == before
