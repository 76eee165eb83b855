"""`semsafe map` and `semsafe label` end to end: ICL frames and a synthetic posed sequence."""
import json

import numpy as np
import pytest
from PIL import Image

from semsafe_ros.cli import main
from semsafe_ros.map import read_ply
from semsafe_ros.mapping.synthetic import living_room, render_view
from semsafe_ros.render.camera import PinholeCamera, look_at


def _run(capsys, argv):
    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_map_icl_writes_ply_with_information(icl_dir, tmp_path, capsys):
    out = tmp_path / 'm.ply'
    rc, stdout, err = _run(capsys, [
        'map', '--color', str(icl_dir / 'image/*.jpg'), '--depth', str(icl_dir / 'depth/*.png'),
        '--poses', str(icl_dir / 'trajectory.log'), '--pose-format', 'open3d-log',
        '--intrinsics', '525,525,319.5,239.5', '--depth-scale', '1000', '--stride', '10',
        '--max-frames', '4', '--out', str(out), '--json'])
    assert rc == 0, err
    d = json.loads(stdout)
    assert d['frames'] == 4 and d['fps'] > 0 and d['gaussians'] > 1000
    g = read_ply(str(out))
    assert len(g) == d['gaussians'] and g.info is not None
    tr = np.trace(g.info, axis1=1, axis2=2)
    assert (tr > 0).mean() > 0.9                       # H_i accumulated for seen Gaussians
    # label it from boxes
    boxes = tmp_path / 'b.json'
    lo, hi = g.bounds()
    c = (lo + hi) / 2
    boxes.write_text(json.dumps([{'label': 'person', 'center': c.tolist(), 'size': [1, 1, 1]}]))
    lab = tmp_path / 'l.ply'
    rc, stdout, err = _run(capsys, ['label', '--map', str(out), '--boxes', str(boxes),
                                    '--out', str(lab), '--json'])
    assert rc == 0, err
    d = json.loads(stdout)
    gl = read_ply(str(lab))
    inside = (np.abs(gl.means - c) <= 0.5).all(axis=1)
    assert d['classes'].get('person', 0) == inside.sum() > 0
    assert np.allclose(gl.kappa[inside], 0.3) and np.allclose(gl.kappa[~inside], 0.7)
    assert np.allclose(gl.info, g.info, rtol=1e-6, atol=1e-6 * np.abs(g.info).max())


def test_map_and_label_images_on_a_synthetic_sequence(tmp_path, capsys):
    cam = PinholeCamera.primesense().scaled(160, 120)
    scene = living_room()
    for sub in ('rgb', 'depth', 'pose', 'label'):
        (tmp_path / sub).mkdir()
    for k in range(4):
        T = look_at((0.6 + 0.3 * k, 0.4, 1.4), (2.5, 2.6, 0.8))
        depth, rgb, cls = render_view(scene, cam, T)
        Image.fromarray(rgb).save(tmp_path / 'rgb' / f'{k:03d}.png')
        Image.fromarray(np.round(depth * 1000).astype(np.uint16)).save(tmp_path / 'depth' / f'{k:03d}.png')
        Image.fromarray(cls.astype(np.uint8)).save(tmp_path / 'label' / f'{k:03d}.png')
        np.savetxt(tmp_path / 'pose' / f'{k:03d}.pose.txt', T)
    intr = f'{cam.fx},{cam.fy},{cam.cx},{cam.cy}'
    poses = str(tmp_path / 'pose' / '*.pose.txt')
    m = tmp_path / 'm.ply'
    rc, stdout, err = _run(capsys, [
        'map', '--color', str(tmp_path / 'rgb/*.png'), '--depth', str(tmp_path / 'depth/*.png'),
        '--poses', poses, '--pose-format', 'matrix-per-frame', '--intrinsics', intr,
        '--pixel-stride', '1', '--voxel-size', '0.05', '--out', str(m), '--json'])
    assert rc == 0, err
    assert json.loads(stdout)['frames'] == 4
    lab = tmp_path / 'l.ply'
    rc, stdout, err = _run(capsys, [
        'label', '--map', str(m), '--labels', str(tmp_path / 'label/*.png'), '--poses', poses,
        '--pose-format', 'matrix-per-frame', '--intrinsics', intr,
        '--depth', str(tmp_path / 'depth/*.png'), '--out', str(lab), '--json'])
    assert rc == 0, err
    d = json.loads(stdout)
    g = read_ply(str(lab))
    assert d['views'] == 4 and set(d['classes']) >= {'wall', 'furniture', 'person', 'glass'}
    truth = scene.contains(g.means, tol=0.005)   # depth was saved in whole millimetres
    right = g.class_id == truth
    # Voxels straddling a box and the floor/wall have no single true class; the confident
    # labels are the ones that must be right.
    assert right.mean() > 0.9, right.mean()
    assert right[g.confidence > 0.9].mean() > 0.97, right[g.confidence > 0.9].mean()


def test_cli_bad_input_is_one_line_error(tmp_path, capsys):
    rc, _, err = _run(capsys, ['map', '--color', str(tmp_path / '*.jpg'), '--depth', 'x',
                               '--poses', 'p', '--intrinsics', '1,1,1,1', '--out', 'o.ply'])
    assert rc == 1 and 'no colour image files' in err
    rc, _, err = _run(capsys, ['label', '--map', str(tmp_path / 'none.ply'), '--labels', 'x*.png',
                               '--out', 'o.ply'])
    assert rc == 1 and err.count('\n') == 1


def test_bench_mapping_speed_runs_with_each_fusion_backend(icl_dir, capsys):
    """`semsafe bench mapping --speed-only` (the command behind the mapper's frame rates,
    also run by scripts/bench_ab.sh): every speed run reports, and the compiled and numpy
    fusion passes build the same number of Gaussians."""
    gaussians = {}
    for backend in ('numpy', 'numba'):
        rc, stdout, err = _run(capsys, ['bench', 'mapping', '--data', str(icl_dir), '--speed-only',
                                        '--max-frames', '3', '--fusion-backend', backend,
                                        '--json'])
        assert rc == 0, err
        d = json.loads(stdout)
        assert d['params']['fusion_backend'] == backend
        runs = ('without_info', 'with_info', 'with_info_in_line', 'with_info_every_5')
        assert all(d[r]['frames'] == 3 and d[r]['fps'] > 0 for r in runs)
        assert d['with_info']['info_compute_seconds_per_frame'] > 0
        gaussians[backend] = {d[r]['gaussians'] for r in runs}
    assert gaussians['numpy'] == gaussians['numba'] and len(gaussians['numpy']) == 1
