"""Map-quality metrics of issue 5: accuracy against a TSDF surface, held-out rendered depth.

- :func:`tsdf_reconstruction`: Open3D ``ScalableTSDFVolume`` mesh of the same
  frames (open3d 0.19; 0.20's hashed volumes extract empty meshes, so an empty
  result raises).
- :func:`surface_accuracy`: mean (and median, p90) distance of the map's means
  to that mesh (exact point-to-triangle distance), and the fraction of the
  surface (area-uniform samples) within ``within`` of a mean.
- :func:`naive_map`: the baseline of the issue, depth points of every k-th frame
  voxel-downsampled.
- :func:`heldout_depth_error`: render the map at full resolution from views
  that were not mapped and compare with their measured depth.
"""
from __future__ import annotations

from typing import Iterable, List

import numpy as np


def _o3d_intrinsic(camera):
    import open3d as o3d
    return o3d.camera.PinholeCameraIntrinsic(int(camera.width), int(camera.height), camera.fx,
                                             camera.fy, camera.cx, camera.cy)


def tsdf_reconstruction(frames: Iterable, camera, voxel_length: float = 0.01,
                        sdf_trunc: float = 0.04, max_depth: float = 6.0):
    """Triangle mesh (open3d) of the frames fused in a ScalableTSDFVolume."""
    import open3d as o3d
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=voxel_length, sdf_trunc=sdf_trunc,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    intr = _o3d_intrinsic(camera)
    n = 0
    for fr in frames:
        depth = np.nan_to_num(fr.depth, nan=0.0).astype(np.float32)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(fr.rgb)), o3d.geometry.Image(depth),
            depth_scale=1.0, depth_trunc=max_depth, convert_rgb_to_intensity=False)
        vol.integrate(rgbd, intr, np.linalg.inv(fr.cam_to_world))
        n += 1
    mesh = vol.extract_triangle_mesh()
    if n == 0 or len(mesh.triangles) == 0:
        raise RuntimeError(f'TSDF reconstruction of {n} frames is empty (open3d '
                           f'{o3d.__version__}; 0.20 hashed volumes are known to do this)')
    return mesh


def sample_surface(mesh, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points uniformly by area on a triangle mesh (deterministic)."""
    V = np.asarray(mesh.vertices)
    F = np.asarray(mesh.triangles)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(F), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    return ((1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri]
            + (s * r2)[:, None] * c[tri])


def surface_accuracy(points: np.ndarray, mesh, within: float = 0.03, samples: int = 200_000,
                     seed: int = 0) -> dict:
    """Accuracy of map points against a reference surface mesh."""
    import open3d as o3d
    from scipy.spatial import cKDTree
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        raise ValueError('surface_accuracy: the map has no points')
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    d = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    surf = sample_surface(mesh, samples, seed)
    dist_s, _ = cKDTree(points).query(surf, distance_upper_bound=within)
    return {'points': int(len(points)), 'mean_distance_m': float(d.mean()),
            'median_distance_m': float(np.median(d)), 'p90_distance_m': float(np.quantile(d, 0.9)),
            'surface_within': within, 'surface_coverage': float(np.isfinite(dist_s).mean())}


def naive_map(frames: Iterable, camera, voxel: float = 0.03, every: int = 10) -> np.ndarray:
    """The issue's baseline: depth points of every ``every``-th frame, voxel-downsampled (open3d)."""
    import open3d as o3d
    pts: List[np.ndarray] = []
    for k, fr in enumerate(frames):
        if k % every:
            continue
        P = camera.backproject(np.nan_to_num(fr.depth, nan=0.0))
        ok = np.isfinite(fr.depth)
        T = fr.cam_to_world
        pts.append(P[ok] @ T[:3, :3].T + T[:3, 3])
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(pts)))
    return np.asarray(pc.voxel_down_sample(voxel).points)


def heldout_depth_error(gmap, frames: Iterable, camera, device=None) -> dict:
    """Median absolute rendered-depth error and coverage over held-out frames.

    Rendered at the frames' full resolution. A valid depth pixel is covered when
    the render's silhouette there is >= 0.5; the error is taken over covered
    valid pixels, |expected rendered depth - measured depth|.
    """
    from semsafe_ros.render.splat import render_map
    errs, covered, valid_total, per_frame = [], 0, 0, []
    for fr in frames:
        r = render_map(gmap, camera, fr.cam_to_world, device=device)
        rd = r.depth.double().cpu().numpy()
        A = r.alpha.double().cpu().numpy()
        ok = np.isfinite(fr.depth)
        cov = ok & (A >= 0.5)
        e = np.abs(rd[cov] - fr.depth[cov])
        errs.append(e)
        covered += int(cov.sum())
        valid_total += int(ok.sum())
        per_frame.append({'frame': int(fr.index), 'median_abs_error_m': float(np.median(e))
                          if len(e) else None, 'coverage': float(cov.sum() / max(ok.sum(), 1))})
    e = np.concatenate(errs) if errs else np.zeros(0)
    if valid_total == 0:
        raise ValueError('held-out frames have no valid depth')
    return {'frames': len(per_frame), 'median_abs_error_m': float(np.median(e)) if len(e) else None,
            'mean_abs_error_m': float(e.mean()) if len(e) else None,
            'p90_abs_error_m': float(np.quantile(e, 0.9)) if len(e) else None,
            'coverage': covered / valid_total, 'per_frame': per_frame}


def evaluate_map(gmap, seq, camera, mapped_indices, holdout_every: int = 0, stride: int = 1,
                 naive_voxel: float = 0.03, naive_every: int = 10, within: float = 0.03) -> dict:
    """All issue-5 map metrics for a map built from ``mapped_indices`` of ``seq``.

    The TSDF reference and the naive baseline use exactly the mapped frames;
    held-out frames are ``i % holdout_every == 0`` within the stride's frames.
    """
    mesh = tsdf_reconstruction((seq.frame(i) for i in mapped_indices), camera)
    out = {'tsdf_triangles': len(mesh.triangles),
           'gaussian_map': surface_accuracy(gmap.means, mesh, within),
           'naive_map': surface_accuracy(
               naive_map((seq.frame(i) for i in mapped_indices), camera, naive_voxel, naive_every),
               mesh, within)}
    out['naive_map']['settings'] = f'depth points of every {naive_every}th mapped frame, ' \
                                   f'voxel-downsampled at {naive_voxel} m'
    if holdout_every and holdout_every > 0:
        held = [i for i in range(0, len(seq), stride) if i % holdout_every == 0]
        out['heldout_depth'] = heldout_depth_error(gmap, (seq.frame(i) for i in held), camera)
    return out
