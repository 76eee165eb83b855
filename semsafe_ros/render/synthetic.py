"""Synthetic Gaussian scenes with known geometry, for the renderer's tests and benchmark.

``plane_map`` tiles a rectangle with flat, surface-aligned Gaussians (thin along
the normal, sized to the grid spacing), the way an RGB-D mapper lays them on a
surface; ``room_map`` builds an ICL-living-room-like box room (floor, ceiling,
four walls and a few boxes) out of such planes, with a checker texture so that
colour carries geometric information.
"""
from __future__ import annotations

import numpy as np

from semsafe_ros.map.gaussians import GaussianMap, rotmat_to_quat


def plane_map(center, u_axis, v_axis, size_u, size_v, spacing, thickness=1e-3, opacity=0.95,
              checker=0.25, colors=((0.8, 0.3, 0.2), (0.2, 0.4, 0.8)), rng=None) -> GaussianMap:
    """Gaussians on the rectangle center + a u + b v, |a| <= size_u/2, |b| <= size_v/2."""
    u = np.asarray(u_axis, float); u /= np.linalg.norm(u)
    v = np.asarray(v_axis, float); v -= u * (u @ v); v /= np.linalg.norm(v)
    n = np.cross(u, v)
    nu, nv = max(1, int(round(size_u / spacing))), max(1, int(round(size_v / spacing)))
    a = (np.arange(nu) + 0.5) / nu * size_u - size_u / 2
    b = (np.arange(nv) + 0.5) / nv * size_v - size_v / 2
    A, B = np.meshgrid(a, b, indexing='ij')
    A, B = A.ravel(), B.ravel()
    if rng is not None:  # small in-plane jitter, as a mapper's means would have
        A = A + rng.uniform(-0.25, 0.25, A.shape) * spacing
        B = B + rng.uniform(-0.25, 0.25, B.shape) * spacing
    means = np.asarray(center, float) + A[:, None] * u + B[:, None] * v
    m = means.shape[0]
    R = np.stack([u, v, n], axis=1)  # columns: local axes in the world
    quats = np.repeat(rotmat_to_quat(R[None]), m, axis=0)
    log_scales = np.log(np.repeat([[0.6 * spacing, 0.6 * spacing, thickness]], m, axis=0))
    cell = (np.floor(A / checker) + np.floor(B / checker)).astype(int) % 2
    rgb = np.asarray(colors, float)[cell]
    from semsafe_ros.map.gaussians import SH_C0, logit
    return GaussianMap(means=means, quats=quats, log_scales=log_scales,
                       opacity_logits=np.full(m, logit(np.array(opacity))),
                       f_dc=(rgb - 0.5) / SH_C0)


def room_map(target_gaussians=50_000, size=(5.0, 4.0, 2.6), seed=0) -> GaussianMap:
    """A closed box room (x, y in [0, size], z up from 0) with three boxes inside; the grid
    spacing is chosen so the map holds about ``target_gaussians`` Gaussians."""
    rng = np.random.default_rng(seed)
    X, Y, Z = size
    boxes = [((1.2, 1.0, 0.4), (0.8, 0.6, 0.8)), ((3.5, 2.8, 0.5), (1.0, 0.8, 1.0)),
             ((2.5, 1.5, 0.25), (0.5, 0.5, 0.5))]
    area = 2 * (X * Y + X * Z + Y * Z) + sum(2 * (sx * sy + sx * sz + sy * sz) for _, (sx, sy, sz) in boxes)
    spacing = float(np.sqrt(area / max(target_gaussians, 1)))
    ex, ey, ez = np.eye(3)
    planes = [((X / 2, Y / 2, 0), ex, ey, X, Y), ((X / 2, Y / 2, Z), ey, ex, Y, X),
              ((X / 2, 0, Z / 2), ez, ex, Z, X), ((X / 2, Y, Z / 2), ex, ez, X, Z),
              ((0, Y / 2, Z / 2), ey, ez, Y, Z), ((X, Y / 2, Z / 2), ez, ey, Z, Y)]
    for (cx, cy, cz), (sx, sy, sz) in boxes:
        planes += [((cx, cy, cz + sz / 2), ex, ey, sx, sy),
                   ((cx - sx / 2, cy, cz), ey, ez, sy, sz), ((cx + sx / 2, cy, cz), ez, ey, sz, sy),
                   ((cx, cy - sy / 2, cz), ez, ex, sz, sx), ((cx, cy + sy / 2, cz), ex, ez, sx, sz)]
    parts = [plane_map(c, u, v, su, sv, spacing, thickness=0.1 * spacing, rng=rng)
             for c, u, v, su, sv in planes]
    out = parts[0]
    for p in parts[1:]:
        out = out.concatenate(p)
    return out


def stacked_planes(layers=6, z0=2.0, gap=0.1, size=1.0, spacing=0.04, opacity=0.9):
    """``layers`` parallel square planes facing -z, ``gap`` apart from ``z0``: seen from the
    origin most (pixel, Gaussian) pairs lie behind the first planes (transmittance ~0), the
    case early ray termination is for. Returns (map, plane index of each Gaussian)."""
    planes = [plane_map([0, 0, z0 + gap * i], [1, 0, 0], [0, 1, 0], size, size, spacing=spacing,
                        opacity=opacity, rng=np.random.default_rng(i)) for i in range(layers)]
    scene = planes[0]
    for g in planes[1:]:
        scene = scene.concatenate(g)
    return scene, np.repeat(np.arange(layers), [len(g) for g in planes])
