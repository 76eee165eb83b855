"""TSDF reference (must not come back empty) and the issue-5 accuracy targets on real ICL frames."""
import numpy as np
import pytest

from semsafe_ros.mapping import evaluation as ev
from semsafe_ros.mapping.frames import RGBDSequence
from semsafe_ros.mapping.fusion import FusionParams, map_sequence
from semsafe_ros.render.camera import PinholeCamera


@pytest.fixture(scope='module')
def icl(icl_dir):
    return RGBDSequence(str(icl_dir / 'image/*.jpg'), str(icl_dir / 'depth/*.png'),
                        str(icl_dir / 'trajectory.log'))


def test_tsdf_reconstruction_is_not_empty(icl):
    mesh = ev.tsdf_reconstruction((icl.frame(i) for i in (0, 20, 40)), PinholeCamera.primesense())
    assert len(mesh.triangles) > 50_000
    lo, hi = np.asarray(mesh.vertices).min(0), np.asarray(mesh.vertices).max(0)
    assert (hi - lo).max() > 2.0          # a room, not a speck


def test_empty_reconstruction_raises():
    with pytest.raises(RuntimeError, match='empty'):
        ev.tsdf_reconstruction([], PinholeCamera.primesense())


@pytest.mark.slow
def test_icl_accuracy_targets_on_the_first_60_frames(icl):
    cam = PinholeCamera.primesense()
    fusion, st = map_sequence(icl, cam, FusionParams(information=False), stride=2, max_frames=30)
    mesh = ev.tsdf_reconstruction((icl.frame(i) for i in st['indices']), cam)
    g = ev.surface_accuracy(fusion.map.means, mesh, samples=50_000)
    naive = ev.surface_accuracy(ev.naive_map((icl.frame(i) for i in st['indices']), cam), mesh,
                                samples=50_000)
    assert g['mean_distance_m'] <= 0.005 and g['surface_coverage'] >= 0.97
    assert g['mean_distance_m'] < naive['mean_distance_m']
    assert g['points'] <= naive['points'] * 1.5


def test_heldout_render_of_a_mapped_view_is_accurate(icl):
    cam = PinholeCamera.primesense().scaled(160, 120)
    fusion, st = map_sequence(icl, PinholeCamera.primesense(), FusionParams(information=False),
                              stride=5, max_frames=6, skip=lambda i: i == 10)
    fr = icl.frame(10)
    small = type(fr)(fr.index, fr.rgb[::4, ::4], fr.depth[1::4, 1::4], fr.cam_to_world)
    r = ev.heldout_depth_error(fusion.map, [small], cam)
    assert r['coverage'] > 0.9 and r['median_abs_error_m'] < 0.02
