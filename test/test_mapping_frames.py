"""Sequence and pose readers: the three pose formats, depth conversion, bad input."""
import numpy as np
import pytest

from semsafe_ros.mapping.frames import (RGBDSequence, depth_to_metres, read_open3d_log,
                                        read_poses, read_tum)


def _poses(n=3):
    out = []
    for k in range(n):
        c, s = np.cos(0.3 * k), np.sin(0.3 * k)
        T = np.eye(4)
        T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        T[:3, 3] = [0.1 * k, -0.2 * k, 0.05]
        out.append(T)
    return np.array(out)


def test_open3d_log_roundtrip(tmp_path):
    P = _poses()
    with open(tmp_path / 't.log', 'w') as f:
        for k, T in enumerate(P):
            f.write(f'{k} {k} {k + 1}\n')
            for row in T:
                f.write(' '.join(f'{x:.8f}' for x in row) + '\n')
    np.testing.assert_allclose(read_open3d_log(str(tmp_path / 't.log')), P, atol=1e-8)


def test_tum_matches_by_timestamp(tmp_path):
    P = _poses(3)
    from semsafe_ros.map.gaussians import rotmat_to_quat
    q = rotmat_to_quat(P[:, :3, :3])  # wxyz
    stamps = [1305031102.1, 1305031102.2, 1305031102.3]
    with open(tmp_path / 'gt.txt', 'w') as f:
        f.write('# timestamp tx ty tz qx qy qz qw\n')
        for k in (2, 0, 1):  # out of order on purpose
            t, w = P[k, :3, 3], q[k]
            f.write(f'{stamps[k]} {t[0]} {t[1]} {t[2]} {w[1]} {w[2]} {w[3]} {w[0]}\n')
    files = [f'/x/{s + 0.004:.6f}.png' for s in stamps]
    np.testing.assert_allclose(read_poses(str(tmp_path / 'gt.txt'), 'tum', files), P, atol=1e-9)
    # frame-number names: in file order
    np.testing.assert_allclose(read_tum(str(tmp_path / 'gt.txt'))[1][0], P[2], atol=1e-9)


def test_matrix_per_frame_and_errors(tmp_path):
    P = _poses(2)
    for k, T in enumerate(P):
        np.savetxt(tmp_path / f'{k:03d}.pose.txt', T)
    np.testing.assert_allclose(read_poses(str(tmp_path / '*.pose.txt'), 'matrix-per-frame'), P)
    np.savetxt(tmp_path / '002.pose.txt', np.ones((2, 2)))
    with pytest.raises(ValueError, match='4x4'):
        read_poses(str(tmp_path / '*.pose.txt'), 'matrix-per-frame')
    with pytest.raises(FileNotFoundError):
        read_poses(str(tmp_path / 'none*.txt'), 'matrix-per-frame')
    with pytest.raises(ValueError, match='pose format'):
        read_poses('x', 'kitti')
    bad = P[0].copy()
    bad[0, 0] = 3.0
    np.savetxt(tmp_path / '002.pose.txt', bad)
    with pytest.raises(ValueError, match='orthonormal'):
        read_poses(str(tmp_path / '*.pose.txt'), 'matrix-per-frame')


def test_depth_conversion_marks_invalid():
    raw = np.array([[0, 1000, 65535], [50, 2500, 7000]], np.uint16)
    m = depth_to_metres(raw, 1000.0, min_depth=0.1, max_depth=6.0)
    assert m.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(m), [[True, False, True], [True, False, True]])
    assert m[1, 1] == pytest.approx(2.5)
    f = np.array([[np.nan, 1.0, np.inf], [-1.0, 2.5, 7.0]], np.float32)
    np.testing.assert_array_equal(np.isnan(depth_to_metres(f)), [[True, False, True], [True, False, False]])
    with pytest.raises(ValueError):
        depth_to_metres(np.zeros((2, 2, 2)))


def test_icl_sequence(icl_dir):
    seq = RGBDSequence(str(icl_dir / 'image/*.jpg'), str(icl_dir / 'depth/*.png'),
                       str(icl_dir / 'trajectory.log'))
    assert len(seq) == 211
    fr = seq.frame(5)
    assert fr.rgb.shape == (480, 640, 3) and fr.rgb.dtype == np.uint8
    assert fr.depth.dtype == np.float32 and 1.0 < np.nanmedian(fr.depth) < 4.0
    assert seq.indices(10, skip=lambda i: i % 20 == 0)[:3] == [10, 30, 50]
    with pytest.raises(ValueError, match='colour images but'):
        RGBDSequence(str(icl_dir / 'image/0000*.jpg'), str(icl_dir / 'depth/*.png'),
                     str(icl_dir / 'trajectory.log'))
