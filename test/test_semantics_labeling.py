"""Semantic labelling on synthetic scenes with known classes: boxes, label images, kappa rule."""
import json

import numpy as np
import pytest

from semsafe_ros.map.gaussians import GaussianMap
from semsafe_ros.mapping.fusion import FusionParams, GaussianFusion
from semsafe_ros.mapping.semantics import ClassTable, SemanticLabeler, load_boxes
from semsafe_ros.mapping.synthetic import living_room, render_view
from semsafe_ros.render.camera import PinholeCamera, look_at

CAM = PinholeCamera.primesense().scaled(160, 120)


def test_class_table_defaults_and_confidence_rule():
    t = ClassTable.default()
    k = dict(zip([c.name for c in t.classes], t.kappas))
    assert k['person'] < k['unknown'] < k['wall'] and k['glass'] < k['unknown']
    assert k['stairs'] < k['unknown'] and k['furniture'] == k['wall'] == 1.0
    person, wall = t.id_for_label('Pedestrian'), t.id_for_label('WALLS')
    assert t.name(person) == 'person' and t.name(wall) == 'wall'
    assert t.id_for_label('spaceship') == t.unknown_id
    conf = np.linspace(0, 1, 11)
    kp, kw = t.kappa(np.full(11, person), conf), t.kappa(np.full(11, wall), conf)
    ku = k['unknown']
    assert kp[0] == pytest.approx(ku) and kp[-1] == pytest.approx(k['person'])
    assert (np.diff(kp) < 0).all() and (np.diff(kw) > 0).all()   # monotone toward unknown
    assert t.kappa(99, 1.0) == pytest.approx(ku)                     # ids not in the table
    with pytest.raises(ValueError, match='kappa'):
        ClassTable.from_dict({'classes': [{'id': 0, 'name': 'unknown', 'kappa': 0.0}]})
    with pytest.raises(ValueError, match='unknown_id'):
        ClassTable.from_dict({'unknown_id': 7, 'classes': [{'id': 0, 'name': 'a', 'kappa': 1}]})


def _random_map(n, lo, hi, seed=0):
    rng = np.random.default_rng(seed)
    means = rng.uniform(lo, hi, (n, 3))
    return GaussianMap.from_covariances(means, np.tile(np.eye(3) * 1e-4, (n, 1, 1)))


def test_label_boxes_matches_ground_truth(tmp_path):
    scene = living_room()
    g = _random_map(20000, (0, 0, 0), (5, 4, 2.6))
    boxes = [{'label': 'sofa', 'center': [1.2, 1.0, 0.4], 'size': [0.8, 0.6, 0.8]},
             {'label': 'person', 'center': [3.6, 2.8, 0.9], 'size': [0.4, 0.4, 1.8], 'yaw': 0.4},
             {'label': 'window', 'center': [2.5, 3.6, 1.0], 'size': [1.2, 0.05, 1.2],
              'quaternion': [1, 0, 0, 0]}]
    (tmp_path / 'b.json').write_text(json.dumps({'boxes': boxes}))
    lab = SemanticLabeler(ClassTable.default())
    out = lab.label_boxes(g, load_boxes(str(tmp_path / 'b.json'), lab.table))
    truth = scene.contains(g.means)
    truth[truth == scene.room.class_id] = lab.table.unknown_id   # outside every box: unknown
    assert (out.class_id == truth).all()
    assert (truth == 3).sum() > 50
    assert np.allclose(out.kappa[truth == 3], 0.3) and np.allclose(out.kappa[truth == 0], 0.7)
    assert np.allclose(out.confidence[truth == 0], 0.0) and np.allclose(out.confidence[truth == 2], 1.0)
    # A nested, smaller box wins: a "glass" box inside the sofa box.
    nested = lab.label_boxes(g, boxes[:1] + [{'label': 'glass', 'center': [1.2, 1.0, 0.4],
                                              'size': [0.2, 0.2, 0.2]}])
    inner = (np.abs(g.means - [1.2, 1.0, 0.4]) <= 0.1).all(axis=1)
    assert inner.any() and (nested.class_id[inner] == 4).all()
    for bad in ([{'label': 'sofa', 'size': [1, 1, 1]}], [{'label': 'x', 'center': [0, 0, 0],
                                                          'size': [1, -1, 1]}], {'nope': 1}):
        with pytest.raises(ValueError):
            lab.label_boxes(g, bad)


@pytest.fixture(scope='module')
def room_views():
    scene = living_room()
    poses = [look_at((0.6 + 0.25 * k, 0.4, 1.4), (2.5 + 0.1 * k, 2.6, 0.8)) for k in range(8)]
    views = [render_view(scene, CAM, T) for T in poses]
    f = GaussianFusion(FusionParams(pixel_stride=1, information=False, voxel_size=0.05))
    for (d, rgb, _), T in zip(views, poses):
        f.integrate(rgb, d, CAM, T)
    g = f.map
    return g, scene.contains(g.means), views, poses


def _ece(conf, correct, bins=10):
    b = np.minimum((conf * bins).astype(int), bins - 1)
    return sum((b == k).mean() * abs(correct[b == k].mean() - conf[b == k].mean())
               for k in range(bins) if (b == k).any())


def test_label_images_clean_and_noisy(room_views):
    g, truth, views, poses = room_views
    assert len(np.unique(truth)) == 4
    rng = np.random.default_rng(3)
    stats = {}
    for noise in (0.0, 0.3):
        lab = SemanticLabeler(ClassTable.default())
        conf_by_views = []
        for k, ((d, _, cls), T) in enumerate(zip(views, poses)):
            c = cls.copy()
            flip = rng.random(c.shape) < noise
            c[flip] = rng.integers(0, 6, int(flip.sum()))
            lab.integrate_label_image(g, c.astype(np.uint16), d, CAM, T)
            if k in (1, 7):
                out = lab.result(g)
                seen = lab.evidence.sum(axis=1) > 0
                conf_by_views.append(out.confidence[seen].mean())
        seen = lab.evidence.sum(axis=1) > 0
        correct = out.class_id[seen] == truth[seen]
        stats[noise] = (correct.mean(), out.confidence[seen].mean(), _ece(out.confidence[seen], correct))
        assert seen.mean() > 0.95
        assert conf_by_views[1] > conf_by_views[0]       # more views, more confidence
        # Unseen Gaussians are unknown with zero confidence; kappa follows the table rule.
        np.testing.assert_allclose(out.kappa, lab.table.kappa(out.class_id, out.confidence))
    acc0, conf0, ece0 = stats[0.0]
    acc3, conf3, ece3 = stats[0.3]
    assert acc0 > 0.98 and acc3 > 0.97
    assert conf3 < conf0
    # Calibration: the reported confidence is conservative (never above the accuracy) and
    # within 0.15 of it after 8 views (measured values in docs/BENCHMARKS.md).
    assert conf3 <= acc3 + 0.01 and ece3 < 0.15 and ece0 < 0.15


def test_label_image_errors(room_views):
    g, _, views, poses = room_views
    lab = SemanticLabeler(ClassTable.default())
    d, _, cls = views[0]
    with pytest.raises(ValueError, match='label image'):
        lab.integrate_label_image(g, cls[:10].astype(np.uint8), d, CAM, poses[0])
    with pytest.raises(ValueError, match='label image'):
        lab.integrate_label_image(g, cls.astype(np.float32), d, CAM, poses[0])
    with pytest.raises(ValueError, match='no label evidence'):
        lab.result(g)
    # Ids outside the table carry no evidence at all.
    lab.integrate_label_image(g, np.full(cls.shape, 200, np.uint8), d, CAM, poses[0])
    assert lab.evidence.sum() == 0
