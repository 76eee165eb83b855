"""Procedural scenes: determinism, labels, annotations, the ground-truth splat, files, CLI."""
import json

import numpy as np
import pytest

from semsafe_ros.cli import main as cli_main
from semsafe_ros.map import read_ply
from semsafe_ros.sim.scenes import (DEFAULT_CLASSES, KINDS, Scene, class_table, make_scene,
                                    sample_splat)


@pytest.mark.parametrize('kind', KINDS)
def test_scene_is_deterministic_and_labelled(kind):
    a, b = make_scene(kind, 5), make_scene(kind, 5)
    assert [o.annotation() for o in a.objects] == [o.annotation() for o in b.objects]
    np.testing.assert_array_equal(a.splat.means, b.splat.means)
    c = make_scene(kind, 6)
    assert [o.annotation() for o in a.objects] != [o.annotation() for o in c.objects]
    labels = {o.label for o in a.objects}
    assert {'wall', 'floor'} <= labels
    assert labels & {'person', 'glass', 'clutter', 'furniture'}
    assert {a.class_of(lbl) for lbl in labels} <= set(a.classes)


@pytest.mark.parametrize('kind', KINDS)
def test_start_and_goal_are_clear_and_inside(kind):
    for seed in range(4):
        s = make_scene(kind, seed)
        lo, hi = s.bounds
        for p in (s.start[:2], s.goal[:2]):
            assert np.all(p > lo[:2]) and np.all(p < hi[:2])
            for o in s.objects:
                if o.label != 'floor':
                    assert not o.footprint_contains(p[None], margin=0.3)[0], (kind, seed, o.label)


def test_splat_lies_on_the_surfaces_with_class_and_kappa():
    s = make_scene('room', 1)
    g = s.splat
    g.validate()
    assert len(g) > 1000
    # Every Gaussian lies on (within float error of) a mesh triangle of its own class.
    import open3d as o3d
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(s.mesh.vertices.astype(np.float32)),
                     o3d.core.Tensor(s.mesh.triangles.astype(np.uint32)))
    res = rc.compute_closest_points(o3d.core.Tensor(g.means.astype(np.float32)))
    d = np.linalg.norm(res['points'].numpy() - g.means, axis=1)
    # Open3D queries in float32: on long sliver faces (a 9 m x 5 cm floor side) that
    # costs a few mm; everywhere else it is exact.
    assert np.median(d) < 1e-5 and d.max() < 5e-3
    tri_class = s.mesh.class_id[res['primitive_ids'].numpy().astype(int)]
    assert np.mean(tri_class == g.class_id) > 0.98   # edges shared by two objects may differ
    assert g.means[:, 2].min() > -1e-6   # nothing under the floor
    kappa = np.array(list(s.classes.values()))
    np.testing.assert_allclose(g.kappa, kappa[g.class_id])
    # Flat: the smallest axis is along the surface normal.
    R = g.rotations
    np.testing.assert_allclose(np.abs(np.einsum('ni,ni->n', R[:, :, 2], g.normals)), 1.0, atol=1e-6)
    assert np.all(g.scales[:, 2] < g.scales[:, 0])


def test_splat_density_scales_count():
    s = make_scene('corridor', 2)
    n1 = len(sample_splat(s.mesh, s.classes, 50.0, 0))
    n2 = len(sample_splat(s.mesh, s.classes, 200.0, 0))
    area = s.mesh.triangle_areas().sum()
    assert 0.5 * 50 * area < n1 < 50 * area   # hidden faces (under the floor, bottoms) skipped
    assert abs(n2 / n1 - 4.0) < 0.2
    with pytest.raises(ValueError):
        sample_splat(s.mesh, s.classes, 0.0)


def test_class_table_defaults_and_config(tmp_path):
    t = class_table(tmp_path / 'missing.yaml')
    assert list(t) == list(DEFAULT_CLASSES)
    assert t['person'] < t['wall'] and all(v > 0 for v in t.values())
    cfg = tmp_path / 'sem.yaml'
    cfg.write_text('classes:\n  - {name: wall, kappa: 1.0}\n  - {name: person, kappa: 0.2}\n'
                   '  - unknown\n')
    t2 = class_table(cfg)
    assert list(t2) == ['wall', 'person', 'unknown'] and t2['person'] == 0.2


def test_labels_resolve_through_the_labellers_aliases(tmp_path):
    cfg = tmp_path / 'sem.yaml'
    cfg.write_text('classes:\n  - {id: 0, name: unknown, kappa: 0.7}\n'
                   '  - {id: 1, name: wall, kappa: 1.0, aliases: [floor, door]}\n'
                   '  - {id: 2, name: person, kappa: 0.3, aliases: [people]}\n')
    from semsafe_ros.sim.scenes import load_class_config
    classes, aliases = load_class_config(cfg)
    assert list(classes) == ['unknown', 'wall', 'person'] and aliases['floor'] == 'wall'
    s = make_scene('room', 0, classes=classes)
    s.aliases = aliases
    assert s.class_index('door') == 1 and s.class_index('clutter') == 0
    assert s.class_index('person') == 2
    bad = tmp_path / 'bad.yaml'
    bad.write_text('classes:\n  - {id: 1, name: wall}\n')
    with pytest.raises(ValueError, match='class ids'):
        load_class_config(bad)


def test_unknown_kind_is_a_clear_error():
    with pytest.raises(ValueError, match='unknown scene kind'):
        make_scene('castle', 0)


def test_save_load_roundtrip_and_cli(tmp_path):
    rc = cli_main(['scene', '--seed', '3', '--kind', 'corridor', '--out', str(tmp_path / 's'),
                   '--splat-density', '60'])
    assert rc == 0
    d = tmp_path / 's'
    for f in ('scene.json', 'annotations.json', 'mesh.npz', 'mesh.ply', 'splat.ply'):
        assert (d / f).stat().st_size > 0
    ann = json.loads((d / 'annotations.json').read_text())
    assert ann and set(ann[0]) == {'label', 'center', 'size', 'yaw'}
    assert all(len(a['center']) == 3 and len(a['size']) == 3 for a in ann)
    s = Scene.load(d)
    ref = make_scene('corridor', 3, splat_density=60)
    assert s.annotations() == ann == ref.annotations()
    np.testing.assert_array_equal(s.mesh.triangles, ref.mesh.triangles)
    g = read_ply(str(d / 'splat.ply'))
    assert len(g) == len(ref.splat) and g.class_id is not None and g.kappa is not None
    with pytest.raises(SystemExit):
        cli_main(['scene', '--kind', 'nope', '--out', str(tmp_path / 'x')])


def test_load_missing_dir_is_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match='scene.json'):
        Scene.load(tmp_path)
