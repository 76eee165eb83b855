"""The attributed Gaussian map, its PLY files and its PointCloud2 body (foundation)."""
import logging
import time

import numpy as np
import pytest

from semsafe_ros.map import GaussianMap, PlyError, PositionUncertainty, read_ply, write_ply
from semsafe_ros.map.cloud import CloudField, decode_cloud, encode_cloud
from semsafe_ros.map.gaussians import quat_to_rotmat, regularised_inverse, rotmat_to_quat


def random_map(n, seed=0, full=False):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    extra = {}
    if full:
        extra = dict(normals=rng.normal(size=(n, 3)), f_rest=rng.normal(size=(n, 45)),
                     class_id=rng.integers(-1, 8, n), confidence=rng.uniform(0, 1, n),
                     kappa=rng.uniform(0.2, 1.0, n))
        A = rng.normal(size=(n, 3, 3))
        extra['info'] = np.einsum('nij,nkj->nik', A, A)
    m = GaussianMap(means=rng.uniform(-1, 1, (n, 3)), quats=q,
                    log_scales=rng.uniform(-6, -2, (n, 3)), opacity_logits=rng.normal(size=n),
                    f_dc=rng.normal(size=(n, 3)), **extra)
    # float32 on disk: make the in-memory values float32-representable for exact comparison
    for name in m.array_names():
        v = getattr(m, name)
        if v is not None and v.dtype == np.float64:
            setattr(m, name, v.astype(np.float32).astype(np.float64))
    return m


def assert_maps_equal(a, b):
    assert len(a) == len(b)
    for name in a.array_names():
        va, vb = getattr(a, name), getattr(b, name)
        assert (va is None) == (vb is None), name
        if va is not None:
            np.testing.assert_array_equal(va, vb, err_msg=name)


def test_plant_counts_extent_and_spd_covariances(plant_map):
    m = plant_map
    assert len(m) == 113_648
    lo, hi = m.bounds()
    np.testing.assert_allclose(hi - lo, [0.52, 1.0, 0.61], atol=0.02)
    assert m.f_rest is None and m.normals is None and m.info is None
    C = m.geometric_covariance()
    np.testing.assert_allclose(C, np.swapaxes(C, 1, 2), atol=1e-15)
    assert np.linalg.eigvalsh(C).min() > 0
    # README: median opacity ~0.2, 23% below 0.1, median scale ~1.5e-3
    assert abs(np.median(m.opacity) - 0.2) < 0.05
    assert abs((m.opacity < 0.1).mean() - 0.23) < 0.02
    assert 5e-4 < np.median(m.scales) < 5e-3


def test_plant_ply_round_trip_exact(plant_map, tmp_path):
    write_ply(tmp_path / 'p.ply', plant_map)
    assert_maps_equal(plant_map, read_ply(tmp_path / 'p.ply'))


def test_full_inria_layout_with_semantics_and_info_round_trip(tmp_path):
    m = random_map(500, full=True)
    write_ply(tmp_path / 'f.ply', m)
    text = (tmp_path / 'f.ply').read_bytes()[:4000].decode('ascii', 'replace')
    for field in ('nx', 'f_rest_44', 'class_id', 'confidence', 'kappa', 'info_00', 'info_22'):
        assert f' {field}\n' in text
    m2 = read_ply(tmp_path / 'f.ply')
    assert_maps_equal(m, m2)
    assert m2.class_id.dtype == np.int32


def test_ascii_ply_is_read(tmp_path):
    header = ('ply\nformat ascii 1.0\nelement vertex 2\n' + ''.join(
        f'property float {n}\n' for n in ['x', 'y', 'z', 'f_dc_0', 'f_dc_1', 'f_dc_2', 'opacity',
                                          'scale_0', 'scale_1', 'scale_2', 'rot_0', 'rot_1',
                                          'rot_2', 'rot_3']) + 'end_header\n')
    body = '1 2 3 0 0 0 0 -3 -3 -3 1 0 0 0\n4 5 6 0 0 0 1 -4 -4 -4 0 1 0 0\n'
    (tmp_path / 'a.ply').write_text(header + body)
    m = read_ply(tmp_path / 'a.ply')
    np.testing.assert_array_equal(m.means, [[1, 2, 3], [4, 5, 6]])


def _write_raw(path, m, mutate=None, truncate=0):
    write_ply(path, m)
    data = bytearray(path.read_bytes())
    if truncate:
        data = data[:-truncate]
    path.write_bytes(bytes(data))
    if mutate:
        mutate(path)


@pytest.mark.parametrize('case, message', [
    ('truncated', 'truncated body'),
    ('missing_field', "missing required fields ['opacity']"),
    ('nan_mean', 'NaN/inf in x/y/z'),
    ('zero_quat', 'zero quaternions'),
    ('not_ply', 'not a PLY file'),
])
def test_malformed_files_name_the_problem(tmp_path, case, message):
    m = random_map(20)
    p = tmp_path / 'bad.ply'
    if case == 'truncated':
        _write_raw(p, m, truncate=7)
    elif case == 'missing_field':
        write_ply(p, m)
        raw = p.read_bytes().replace(b'property float opacity\n', b'property float opacitz\n')
        p.write_bytes(raw)
    elif case == 'nan_mean':
        m.means[3, 1] = np.nan
        write_ply(p, m)
    elif case == 'zero_quat':
        m.quats[5] = 0.0
        write_ply(p, m)
    elif case == 'not_ply':
        p.write_text('hello')
    with pytest.raises(PlyError, match=message.replace('[', r'\[').replace(']', r'\]')):
        read_ply(p)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match='map file not found'):
        read_ply(tmp_path / 'nope.ply')


def test_inf_opacity_and_unnormalised_quats_are_repaired_with_warning(tmp_path, caplog):
    m = random_map(10)
    m.opacity_logits[2] = np.inf
    m.quats[4] *= 3.0
    write_ply(tmp_path / 'r.ply', m)
    with caplog.at_level(logging.WARNING):
        r = read_ply(tmp_path / 'r.ply')
    assert 'infinite opacity' in caplog.text and 'unnormalised quaternions' in caplog.text
    assert np.isfinite(r.opacity_logits).all() and r.opacity[2] > 0.99
    np.testing.assert_allclose(np.linalg.norm(r.quats, axis=1), 1.0, atol=1e-6)


def test_from_covariances_recovers_the_covariance():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(50, 3, 3))
    cov = np.einsum('nij,nkj->nik', A, A) + 1e-3 * np.eye(3)
    m = GaussianMap.from_covariances(rng.normal(size=(50, 3)), cov)
    np.testing.assert_allclose(m.geometric_covariance(), cov, rtol=1e-8, atol=1e-10)
    R = m.rotations
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_allclose(quat_to_rotmat(rotmat_to_quat(R)), R, atol=1e-9)


def test_position_covariance_prior_and_information():
    m = random_map(4)
    assert np.all(m.position_covariance() == 0)  # prior map: Sigma_pos = 0 by default
    P = m.position_covariance(PositionUncertainty(prior_var=0.01))
    np.testing.assert_allclose(P[0], 0.01 * np.eye(3))
    model = PositionUncertainty(noise_var=1e-4, reg=1.0)
    m.info = np.zeros((4, 3, 3))
    m.invalidate()
    big = m.position_covariance(model)
    m.info = np.broadcast_to(100.0 * np.eye(3), (4, 3, 3)).copy()
    m.invalidate()
    small = m.position_covariance(model)
    assert np.all(np.trace(small, axis1=1, axis2=2) < np.trace(big, axis1=1, axis2=2))


def test_regularised_inverse_equals_lapack_and_rejects_indefinite():
    # random PSD information over eight decades (one view to many, and rank-deficient ones:
    # a single depth ray informs one direction), the mapper's reg; against numpy's inverse
    rng = np.random.default_rng(0)
    n = 4000
    J = rng.normal(size=(n, 3, 3)) * 10.0 ** rng.uniform(-1, 3, (n, 1, 1))
    J[: n // 4, 1:] = 0.0                                   # rank 1
    H = np.einsum('nki,nkj->nij', J, J)
    for reg in (16.0, 1e4):
        ref = np.linalg.inv(H + reg * np.eye(3))
        got = regularised_inverse(H, reg)
        np.testing.assert_allclose(got, np.swapaxes(got, 1, 2), rtol=0, atol=0)
        err = np.abs(got - ref).max(axis=(1, 2)) / np.abs(ref).max(axis=(1, 2))
        cond = np.linalg.cond(H + reg * np.eye(3))
        assert (err <= 1e-14 * cond + 1e-15).all()
    bad = np.zeros((2, 3, 3))
    bad[1] = -np.eye(3)
    with pytest.raises(ValueError, match='positive definite'):
        regularised_inverse(bad, 0.5)
    bad[1] = np.nan
    with pytest.raises(ValueError, match='positive definite'):
        regularised_inverse(bad, 0.5)


def test_concatenate_fills_absent_optional_fields():
    a, b = random_map(5), random_map(7, seed=1, full=True)
    c = a.concatenate(b)
    assert len(c) == 12
    np.testing.assert_array_equal(c.kappa[:5], 1.0)
    np.testing.assert_array_equal(c.class_id[:5], -1)
    np.testing.assert_array_equal(c.info[:5], 0.0)
    assert c.f_rest is None  # degrees differ: only the shared degree-0 colour is kept


def test_to_torch_shares_memory():
    torch = pytest.importorskip('torch')
    m = random_map(8)
    t = m.to_torch()
    t['means'][0, 0] = 42.0
    assert m.means[0, 0] == 42.0
    assert t['means'].dtype == torch.float64


def test_shape_mismatch_is_rejected():
    with pytest.raises(ValueError, match='GaussianMap.quats has shape'):
        GaussianMap(np.zeros((3, 3)), np.zeros((2, 4)), np.zeros((3, 3)), np.zeros(3),
                    np.zeros((3, 3)))


def test_empty_map_round_trips(tmp_path):
    write_ply(tmp_path / 'e.ply', GaussianMap.empty())
    e = read_ply(tmp_path / 'e.ply')
    assert len(e) == 0
    body = encode_cloud(e)
    assert len(decode_cloud(body.fields, body.point_step, body.width, 1, body.data)) == 0


def test_point_cloud_round_trip_500k(plant_map):
    # 500,000 Gaussians (plant tiled) with semantics and information
    reps = -(-500_000 // len(plant_map))
    big = plant_map
    for _ in range(reps - 1):
        big = big.concatenate(plant_map)
    big = big.subset(np.arange(500_000))
    big.kappa = np.full(len(big), 0.5)
    big.class_id = np.zeros(len(big), dtype=np.int32)
    big.info = np.broadcast_to(np.eye(3), (len(big), 3, 3)).copy()
    big.info = big.info.astype(np.float32).astype(np.float64)
    t0 = time.perf_counter()
    body = encode_cloud(big)
    t1 = time.perf_counter()
    back = decode_cloud(body.fields, body.point_step, body.width, 1, body.data)
    t2 = time.perf_counter()
    assert_maps_equal(big, back)
    print(f'\nPointCloud2 500k: encode {1e3 * (t1 - t0):.1f} ms, decode {1e3 * (t2 - t1):.1f} ms, '
          f'{len(body.data) / 1e6:.1f} MB')


def test_point_cloud_decode_rejects_malformed():
    m = random_map(10)
    body = encode_cloud(m)
    with pytest.raises(ValueError, match='expected'):
        decode_cloud(body.fields, body.point_step, body.width, 1, body.data[:-10])
    with pytest.raises(ValueError, match='missing fields'):
        decode_cloud([CloudField('x', 0, 7)], 4, 1, 1, b'\0' * 4)
    with pytest.raises(ValueError, match='unknown datatype'):
        decode_cloud([CloudField('x', 0, 99)], 4, 1, 1, b'\0' * 4)
