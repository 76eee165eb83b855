"""Procedural indoor scenes with ground-truth geometry and semantics.

A :class:`Scene` is what the simulator treats as the real world:

- ``objects``: labelled primitives (boxes, cylinders) with InteriorGS-style
  box annotations ``{label, center, size, yaw}``;
- ``mesh``: one triangle mesh of all objects with a class id, an object id
  and a colour per triangle (what the raycast sensors see and what collisions
  are checked against);
- ``splat``: a ground-truth :class:`GaussianMap` sampled from the surfaces
  (flat, surface-aligned Gaussians carrying ``class_id`` and ``kappa``).

Scenes built by tiling the real splat ``plant.ply`` have no mesh: the splat
itself (at full resolution) is the ground truth.

Coordinates: metres, z up, floor at z = 0. Generation is deterministic in the
seed (one ``numpy.random.default_rng(seed)`` stream per scene).
"""
from __future__ import annotations

import json
import math
import os
import pathlib
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence

import numpy as np

from semsafe_ros.map import GaussianMap, read_ply, write_ply
from semsafe_ros.map.gaussians import SH_C0, logit, rotmat_to_quat

KINDS = ('room', 'corridor', 'office', 'hall')

# Class names (shared with the labeller's config/semantics.yaml) and the
# default kappa (smaller = more hazardous, DESIGN.md section 2). Used when the
# config file is absent or does not list a class.
DEFAULT_CLASSES = ('person', 'glass', 'stairs', 'wall', 'floor', 'door', 'furniture',
                   'clutter', 'unknown')
DEFAULT_KAPPA = {'person': 0.3, 'glass': 0.5, 'stairs': 0.4, 'wall': 1.0, 'floor': 1.0,
                 'door': 0.8, 'furniture': 0.9, 'clutter': 0.8, 'unknown': 0.6}

_CLASS_COLOURS = {'person': (0.85, 0.45, 0.35), 'glass': (0.70, 0.85, 0.95),
                  'stairs': (0.55, 0.45, 0.35), 'wall': (0.88, 0.86, 0.80),
                  'floor': (0.45, 0.42, 0.40), 'door': (0.60, 0.40, 0.20),
                  'furniture': (0.35, 0.50, 0.65), 'clutter': (0.80, 0.70, 0.20),
                  'unknown': (0.5, 0.5, 0.5)}

_REPO = pathlib.Path(__file__).resolve().parents[2]


def semantics_config_path() -> pathlib.Path:
    return _REPO / 'config' / 'semantics.yaml'


def load_class_config(path: Optional[os.PathLike] = None):
    """``(classes, aliases)``: ordered ``{class name: kappa}`` (class id = position) and
    ``{object label: class name}``.

    Reads config/semantics.yaml (the labeller's class table) when it exists:
    a ``classes`` list of names or of ``{name, kappa[, id][, aliases]}``
    mappings (sorted by ``id`` when given; ids must then be 0..K-1), optionally
    a ``kappa`` mapping, also nested under ``<node>: ros__parameters:``. Without
    the file: :data:`DEFAULT_CLASSES` / :data:`DEFAULT_KAPPA`, no aliases.
    Scene object labels that are neither a class nor an alias map to
    ``unknown``.
    """
    path = pathlib.Path(path) if path is not None else semantics_config_path()
    table = dict(DEFAULT_KAPPA)
    if not path.exists():
        return {name: table[name] for name in DEFAULT_CLASSES}, {}
    import yaml
    with open(path) as f:
        cfg = yaml.safe_load(f) or {}
    if 'classes' not in cfg:
        for v in cfg.values():
            if isinstance(v, dict):
                inner = v.get('ros__parameters', v)
                if 'classes' in inner:
                    cfg = inner
                    break
    entries, aliases = [], {}
    for k, entry in enumerate(cfg.get('classes', DEFAULT_CLASSES)):
        if isinstance(entry, dict):
            name = str(entry.get('name'))
            if 'kappa' in entry:
                table[name] = float(entry['kappa'])
            for al in entry.get('aliases', []) or []:
                aliases[str(al)] = name
            entries.append((int(entry.get('id', k)), name))
        else:
            entries.append((k, str(entry)))
    entries.sort()
    if [i for i, _ in entries] != list(range(len(entries))):
        raise ValueError(f'{path}: class ids must be 0..{len(entries) - 1}, got '
                         f'{[i for i, _ in entries]}')
    names = [n for _, n in entries]
    kappa_cfg = cfg.get('kappa', {})
    if isinstance(kappa_cfg, dict):
        table.update({str(k): float(v) for k, v in kappa_cfg.items()})
    elif isinstance(kappa_cfg, (list, tuple)) and len(kappa_cfg) == len(names):
        table.update({n: float(k) for n, k in zip(names, kappa_cfg)})
    classes = {n: table.get(n, table.get('unknown', 1.0)) for n in names}
    return classes, {a: n for a, n in aliases.items() if a not in classes}


def class_table(path: Optional[os.PathLike] = None) -> Dict[str, float]:
    """Ordered ``{class name: kappa}`` (see :func:`load_class_config`)."""
    return load_class_config(path)[0]


# ---------------------------------------------------------------------------
# Meshes
# ---------------------------------------------------------------------------
@dataclass
class TriMesh:
    """Triangle soup with per-triangle attributes (float64 vertices, int32 indices)."""

    vertices: np.ndarray          # (V, 3)
    triangles: np.ndarray         # (T, 3)
    class_id: np.ndarray          # (T,) int32
    object_id: np.ndarray         # (T,) int32, index into Scene.objects
    color: np.ndarray             # (T, 3) float in [0, 1]

    def __len__(self):
        return int(self.triangles.shape[0])

    def triangle_areas(self) -> np.ndarray:
        a, b, c = (self.vertices[self.triangles[:, k]] for k in range(3))
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)

    def triangle_normals(self) -> np.ndarray:
        a, b, c = (self.vertices[self.triangles[:, k]] for k in range(3))
        n = np.cross(b - a, c - a)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def select(self, tri_mask: np.ndarray) -> 'TriMesh':
        return TriMesh(self.vertices, self.triangles[tri_mask], self.class_id[tri_mask],
                       self.object_id[tri_mask], self.color[tri_mask])

    @staticmethod
    def concatenate(meshes: Sequence['TriMesh']) -> 'TriMesh':
        if not meshes:
            return TriMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, np.int32),
                           np.zeros(0, np.int32), np.zeros((0, 3)))
        offs = np.cumsum([0] + [m.vertices.shape[0] for m in meshes[:-1]])
        return TriMesh(np.concatenate([m.vertices for m in meshes]),
                       np.concatenate([m.triangles + o for m, o in zip(meshes, offs)]).astype(np.int32),
                       np.concatenate([m.class_id for m in meshes]).astype(np.int32),
                       np.concatenate([m.object_id for m in meshes]).astype(np.int32),
                       np.concatenate([m.color for m in meshes]))


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# Unit box corners and its 12 outward-wound triangles.
_BOX_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
_BOX_TRIS = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],   # -x, +x
                      [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],   # -y, +y
                      [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])  # -z, +z


def _box_geometry(size):
    return _BOX_CORNERS * np.asarray(size, dtype=np.float64), _BOX_TRIS


def _cylinder_geometry(size, segments=16):
    """Vertical cylinder (elliptic when size x != y) inscribed in the box ``size``."""
    ang = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    ring = np.stack([0.5 * size[0] * np.cos(ang), 0.5 * size[1] * np.sin(ang)], axis=1)
    lo = np.column_stack([ring, np.full(segments, -0.5 * size[2])])
    hi = np.column_stack([ring, np.full(segments, 0.5 * size[2])])
    v = np.concatenate([lo, hi, [[0, 0, -0.5 * size[2]], [0, 0, 0.5 * size[2]]]])
    i = np.arange(segments)
    j = (i + 1) % segments
    side = np.concatenate([np.stack([i, j, segments + j], 1), np.stack([i, segments + j, segments + i], 1)])
    bottom = np.stack([np.full(segments, 2 * segments), j, i], 1)
    top = np.stack([np.full(segments, 2 * segments + 1), segments + i, segments + j], 1)
    return v, np.concatenate([side, bottom, top])


@dataclass
class SceneObject:
    """One labelled primitive; its box is also its InteriorGS-style annotation."""

    label: str
    center: np.ndarray            # (3,) box centre [m]
    size: np.ndarray              # (3,) box extents along its own axes [m]
    yaw: float = 0.0              # rotation about z [rad]
    shape: str = 'box'            # 'box' | 'cylinder'
    color: Optional[np.ndarray] = None

    def annotation(self) -> dict:
        return {'label': self.label, 'center': [float(v) for v in self.center],
                'size': [float(v) for v in self.size], 'yaw': float(self.yaw)}

    def mesh(self, class_id: int, object_id: int) -> TriMesh:
        geo = _cylinder_geometry if self.shape == 'cylinder' else _box_geometry
        v, t = geo(np.asarray(self.size, dtype=np.float64))
        v = v @ _rot_z(self.yaw).T + np.asarray(self.center, dtype=np.float64)
        col = np.asarray(self.color if self.color is not None else _CLASS_COLOURS.get(self.label, (0.5,) * 3))
        n = t.shape[0]
        return TriMesh(v, t.astype(np.int32), np.full(n, class_id, np.int32),
                       np.full(n, object_id, np.int32), np.broadcast_to(col, (n, 3)).copy())

    def footprint_contains(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points (K, 2) lie inside the object's footprint grown by ``margin``."""
        d = (np.asarray(xy).reshape(-1, 2) - self.center[:2]) @ _rot_z(self.yaw)[:2, :2]
        return np.all(np.abs(d) <= 0.5 * self.size[:2] + margin, axis=1)


# ---------------------------------------------------------------------------
# The scene
# ---------------------------------------------------------------------------
@dataclass
class Scene:
    """Ground-truth world: objects, their mesh, a splat, a start and a goal."""

    kind: str
    seed: int
    objects: List[SceneObject]
    classes: Dict[str, float]                  # ordered name -> kappa
    start: np.ndarray                          # (4,) x, y, z, yaw
    goal: np.ndarray                           # (3,)
    bounds: np.ndarray                         # (2, 3) min / max corner of the world
    splat_density: float = 150.0               # Gaussians per m^2 of surface
    meta: dict = field(default_factory=dict)
    aliases: Dict[str, str] = field(default_factory=dict)   # object label -> class name
    _mesh: Optional[TriMesh] = field(default=None, repr=False)
    _splat: Optional[GaussianMap] = field(default=None, repr=False)

    @property
    def class_names(self) -> List[str]:
        return list(self.classes)

    def class_of(self, label: str) -> str:
        """The class an object label belongs to (itself, its alias, else unknown)."""
        if label in self.classes:
            return label
        if label in self.aliases:
            return self.aliases[label]
        if 'unknown' not in self.classes:
            raise ValueError(f'label {label!r} is not a class of {self.class_names} and the '
                             'table has no unknown class')
        return 'unknown'

    def class_index(self, label: str) -> int:
        return self.class_names.index(self.class_of(label))

    @property
    def mesh(self) -> Optional[TriMesh]:
        if self._mesh is None and self.objects:
            self._mesh = TriMesh.concatenate([o.mesh(self.class_index(o.label), k)
                                              for k, o in enumerate(self.objects)])
        return self._mesh

    @property
    def splat(self) -> GaussianMap:
        if self._splat is None:
            self._splat = sample_splat(self.mesh, self.classes, self.splat_density, self.seed)
        return self._splat

    def annotations(self) -> List[dict]:
        return [o.annotation() for o in self.objects]

    def summary(self) -> dict:
        counts: Dict[str, int] = {}
        for o in self.objects:
            counts[o.label] = counts.get(o.label, 0) + 1
        return {'kind': self.kind, 'seed': int(self.seed), 'objects': len(self.objects),
                'object_counts': counts, 'triangles': 0 if self.mesh is None else len(self.mesh),
                'gaussians': len(self.splat), 'start': self.start.tolist(),
                'goal': self.goal.tolist(), 'bounds': self.bounds.tolist(),
                'classes': self.class_names, 'kappa': self.classes, 'aliases': self.aliases}

    # ---- files ---------------------------------------------------------
    def save(self, out_dir: os.PathLike) -> dict:
        """Write scene.json, annotations.json, mesh.npz, mesh.ply and splat.ply; return paths."""
        out = pathlib.Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = {'scene': out / 'scene.json', 'annotations': out / 'annotations.json',
                 'splat': out / 'splat.ply'}
        meta = dict(self.summary(), splat_density=self.splat_density, meta=self.meta,
                    objects_full=[dict(o.annotation(), shape=o.shape,
                                       color=None if o.color is None else list(map(float, o.color)))
                                  for o in self.objects])
        paths['scene'].write_text(json.dumps(meta, indent=1))
        paths['annotations'].write_text(json.dumps(self.annotations(), indent=1))
        write_ply(str(paths['splat']), self.splat)
        if self.mesh is not None:
            m = self.mesh
            paths['mesh'] = out / 'mesh.npz'
            np.savez_compressed(paths['mesh'], vertices=m.vertices, triangles=m.triangles,
                                class_id=m.class_id, object_id=m.object_id, color=m.color)
            paths['mesh_ply'] = out / 'mesh.ply'
            _write_mesh_ply(paths['mesh_ply'], m)
        return {k: str(v) for k, v in paths.items()}

    @classmethod
    def load(cls, scene_dir: os.PathLike) -> 'Scene':
        d = pathlib.Path(scene_dir)
        if not (d / 'scene.json').exists():
            raise FileNotFoundError(f'{d}: no scene.json (write one with "semsafe scene")')
        meta = json.loads((d / 'scene.json').read_text())
        objects = [SceneObject(o['label'], np.array(o['center']), np.array(o['size']), o['yaw'],
                               o.get('shape', 'box'),
                               None if o.get('color') is None else np.array(o['color']))
                   for o in meta.get('objects_full', [])]
        scene = cls(kind=meta['kind'], seed=meta['seed'], objects=objects,
                    classes={n: float(meta['kappa'][n]) for n in meta['classes']},
                    start=np.array(meta['start'], dtype=np.float64),
                    goal=np.array(meta['goal'], dtype=np.float64),
                    bounds=np.array(meta['bounds'], dtype=np.float64),
                    splat_density=meta.get('splat_density', 150.0), meta=meta.get('meta', {}),
                    aliases=dict(meta.get('aliases', {})))
        if (d / 'mesh.npz').exists():
            z = np.load(d / 'mesh.npz')
            scene._mesh = TriMesh(z['vertices'], z['triangles'], z['class_id'], z['object_id'],
                                  z['color'])
        if (d / 'splat.ply').exists():
            scene._splat = read_ply(str(d / 'splat.ply'))
        return scene


def _write_mesh_ply(path, m: TriMesh):
    """Binary PLY with per-face class/object ids, for viewers (vertices unshared)."""
    v = m.vertices[m.triangles.reshape(-1)].astype('<f4')
    rgb = (np.repeat(m.color, 3, axis=0) * 255).round().astype('u1')
    vert = np.empty(v.shape[0], dtype=[('x', '<f4'), ('y', '<f4'), ('z', '<f4'),
                                       ('red', 'u1'), ('green', 'u1'), ('blue', 'u1')])
    vert['x'], vert['y'], vert['z'] = v[:, 0], v[:, 1], v[:, 2]
    vert['red'], vert['green'], vert['blue'] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    face = np.empty(len(m), dtype=[('n', 'u1'), ('v', '<i4', (3,)), ('class_id', '<i4'),
                                   ('object_id', '<i4')])
    face['n'] = 3
    face['v'] = np.arange(3 * len(m), dtype='<i4').reshape(-1, 3)
    face['class_id'], face['object_id'] = m.class_id, m.object_id
    header = ('ply\nformat binary_little_endian 1.0\ncomment semsafe_ros scene mesh\n'
              f'element vertex {vert.shape[0]}\nproperty float x\nproperty float y\n'
              'property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n'
              f'element face {len(m)}\nproperty list uchar int vertex_indices\n'
              'property int class_id\nproperty int object_id\nend_header\n')
    with open(path, 'wb') as f:
        f.write(header.encode('ascii'))
        f.write(vert.tobytes())
        f.write(face.tobytes())


# ---------------------------------------------------------------------------
# Ground-truth splat from surfaces
# ---------------------------------------------------------------------------
def sample_splat(mesh: TriMesh, classes: Dict[str, float], density: float = 150.0,
                 seed: int = 0, thickness: float = 0.004, opacity: float = 0.9) -> GaussianMap:
    """Flat Gaussians sampled uniformly on the surfaces (``density`` per m^2).

    Each Gaussian lies in its triangle's plane (its smallest axis along the
    normal, scale ``thickness``), with an in-plane scale of half the mean
    sample spacing, so the splat covers the surface without large gaps. It
    carries the triangle's class id and that class's kappa.
    """
    if mesh is None or len(mesh) == 0:
        return GaussianMap.empty()
    if not density > 0:
        raise ValueError(f'splat density must be > 0, got {density}')
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7]))
    areas = mesh.triangle_areas()
    # No Gaussians where no camera can look: below the floor's top and on the
    # bottom faces of objects resting on the floor.
    centroid_z = mesh.vertices[mesh.triangles].mean(axis=1)[:, 2]
    hidden = (centroid_z < -1e-6) | ((np.abs(centroid_z) < 1e-6) & (mesh.triangle_normals()[:, 2] < -0.5))
    areas = np.where(hidden, 0.0, areas)
    counts = rng.poisson(areas * density)
    tri = np.repeat(np.arange(len(mesh)), counts)
    if tri.size == 0:
        return GaussianMap.empty()
    a, b, c = (mesh.vertices[mesh.triangles[tri, k]] for k in range(3))
    r1, r2 = rng.random(tri.size), rng.random(tri.size)
    flip = r1 + r2 > 1.0
    r1[flip], r2[flip] = 1.0 - r1[flip], 1.0 - r2[flip]
    means = a + r1[:, None] * (b - a) + r2[:, None] * (c - a)
    normal = mesh.triangle_normals()[tri]
    e1 = (b - a) / np.maximum(np.linalg.norm(b - a, axis=1, keepdims=True), 1e-12)
    e2 = np.cross(normal, e1)
    R = np.stack([e1, e2, normal], axis=2)   # columns: in-plane, in-plane, normal
    spacing = 0.5 / math.sqrt(density)
    log_scales = np.log(np.column_stack([np.full(tri.size, spacing)] * 2
                                        + [np.full(tri.size, thickness)]))
    rgb = np.clip(mesh.color[tri] + rng.normal(0.0, 0.03, (tri.size, 3)), 0.0, 1.0)
    cid = mesh.class_id[tri].astype(np.int32)
    kappa_by_id = np.array(list(classes.values()), dtype=np.float64)
    return GaussianMap(means=means, quats=rotmat_to_quat(R), log_scales=log_scales,
                       opacity_logits=np.full(tri.size, float(logit(np.array(opacity)))),
                       f_dc=(rgb - 0.5) / SH_C0, normals=normal, class_id=cid,
                       confidence=np.ones(tri.size), kappa=kappa_by_id[cid])


# ---------------------------------------------------------------------------
# Procedural generators
# ---------------------------------------------------------------------------
WALL_T = 0.10        # wall thickness [m]
WALL_H = 2.5         # wall height [m]
DOOR_W = 1.0         # door opening [m]


def _wall_with_doors(p0, p1, doors: Sequence[float], label='wall',
                     width: float = DOOR_W) -> List[SceneObject]:
    """Wall segment from p0 to p1 (xy), with openings ``width`` wide centred at the fractions
    ``doors``."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    length = float(np.linalg.norm(p1 - p0))
    d = (p1 - p0) / length
    yaw = math.atan2(d[1], d[0])
    cuts = sorted((f * length - width / 2, f * length + width / 2) for f in doors)
    out, s = [], 0.0
    for lo, hi in cuts + [(length, length)]:
        if lo - s > 0.05:
            mid = p0 + d * 0.5 * (s + lo)
            out.append(SceneObject(label, np.array([mid[0], mid[1], WALL_H / 2]),
                                   np.array([lo - s, WALL_T, WALL_H]), yaw))
        s = hi
    return out


def _door_panel(p0, p1, frac, rng) -> SceneObject:
    """An open door leaf hinged at one side of the opening, ajar at a random angle."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    length = float(np.linalg.norm(p1 - p0))
    d = (p1 - p0) / length
    hinge = p0 + d * (frac * length - DOOR_W / 2)
    yaw = math.atan2(d[1], d[0]) + rng.uniform(1.2, 1.5) * rng.choice([-1, 1])
    leaf = np.array([math.cos(yaw), math.sin(yaw)]) * (0.9 * DOOR_W / 2)
    c = hinge + leaf
    return SceneObject('door', np.array([c[0], c[1], 1.0]), np.array([0.9 * DOOR_W, 0.04, 2.0]), yaw)


_FURNITURE = {  # size ranges (min, max) per axis, shape
    'table': ((0.8, 0.6, 0.72), (1.6, 1.0, 0.78), 'box'),
    'shelf': ((0.8, 0.3, 1.4), (1.6, 0.45, 2.0), 'box'),
    'sofa': ((1.6, 0.8, 0.7), (2.2, 1.0, 0.9), 'box'),
    'chair': ((0.45, 0.45, 0.9), (0.55, 0.55, 1.0), 'box'),
    'cabinet': ((0.5, 0.5, 0.9), (1.0, 0.6, 1.2), 'box'),
}


class _Placer:
    """Rejection sampling of footprints that keep a passage between objects."""

    def __init__(self, rng, lo, hi, keep_clear: Sequence[np.ndarray], gap: float):
        self.rng, self.lo, self.hi, self.gap = rng, np.asarray(lo, float), np.asarray(hi, float), gap
        self.placed: List[SceneObject] = []
        self.keep_clear = [np.asarray(p, float)[:2] for p in keep_clear]

    def _ok(self, obj: SceneObject, clear_r: float) -> bool:
        corners = (np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]]) * 0.5 * obj.size[:2]) \
            @ _rot_z(obj.yaw)[:2, :2].T + obj.center[:2]
        if (corners < self.lo).any() or (corners > self.hi).any():
            return False
        if any(obj.footprint_contains(p[None], clear_r)[0] for p in self.keep_clear):
            return False
        r_obj = 0.5 * float(np.linalg.norm(obj.size[:2]))
        for o in self.placed:
            r_o = 0.5 * float(np.linalg.norm(o.size[:2]))
            if np.linalg.norm(o.center[:2] - obj.center[:2]) < r_obj + r_o + self.gap:
                return False
        return True

    def place(self, label, size, z_base=0.0, shape='box', yaw=None, tries=60, clear_r=1.0,
              snap_yaw=True, gap=None) -> Optional[SceneObject]:
        size = np.asarray(size, float)
        saved, self.gap = self.gap, self.gap if gap is None else gap
        for _ in range(tries):
            xy = self.rng.uniform(self.lo, self.hi)
            y = yaw if yaw is not None else (self.rng.integers(4) * math.pi / 2 if snap_yaw
                                             else self.rng.uniform(-math.pi, math.pi))
            obj = SceneObject(label, np.array([xy[0], xy[1], z_base + size[2] / 2]), size, float(y),
                              shape)
            if self._ok(obj, clear_r):
                self.placed.append(obj)
                self.gap = saved
                return obj
        self.gap = saved
        return None


def _sample_size(rng, kind):
    lo, hi, shape = _FURNITURE[kind]
    return rng.uniform(lo, hi), shape


def _person(placer: _Placer, rng, **kw):
    h = rng.uniform(1.55, 1.85)
    return placer.place('person', (rng.uniform(0.4, 0.5), rng.uniform(0.3, 0.4), h),
                        shape='cylinder', snap_yaw=False, **kw)


def _fill(placer, rng, n_furniture, n_people, n_glass, n_clutter, clear_r):
    for _ in range(n_furniture):
        kind = rng.choice(list(_FURNITURE))
        size, shape = _sample_size(rng, kind)
        placer.place('furniture', size, shape=shape, clear_r=clear_r)
    for _ in range(n_glass):
        placer.place('glass', (rng.uniform(1.0, 1.8), 0.02, rng.uniform(1.8, 2.2)), clear_r=clear_r)
    for _ in range(n_people):
        _person(placer, rng, clear_r=clear_r)
    for _ in range(n_clutter):
        placer.place('clutter', rng.uniform((0.15, 0.15, 0.1), (0.45, 0.45, 0.5)),
                     snap_yaw=False, clear_r=clear_r, gap=0.8)


def _floor(lo, hi) -> SceneObject:
    c = 0.5 * (np.asarray(lo) + np.asarray(hi))
    return SceneObject('floor', np.array([c[0], c[1], -0.025]),
                       np.array([hi[0] - lo[0], hi[1] - lo[1], 0.05]), 0.0)


def _room(rng) -> dict:
    W, D = rng.uniform(6.0, 9.0), rng.uniform(5.0, 7.0)
    lo, hi = np.array([0.0, 0.0]), np.array([W, D])
    door_frac = rng.uniform(0.3, 0.7)
    objs = [_floor(lo - WALL_T, hi + WALL_T)]
    objs += _wall_with_doors((0, 0), (W, 0), [])
    objs += _wall_with_doors((W, 0), (W, D), [])
    objs += _wall_with_doors((W, D), (0, D), [door_frac])
    objs += _wall_with_doors((0, D), (0, 0), [])
    objs.append(_door_panel((W, D), (0, D), door_frac, rng))
    start = np.array([0.8, rng.uniform(0.8, D - 0.8), 0.0, 0.0])
    goal = np.array([W - 0.8, rng.uniform(0.8, D - 0.8), 0.0])
    placer = _Placer(rng, lo + 0.2, hi - 0.2, [start, goal], gap=1.0)
    placer.placed.append(objs[-1])
    _fill(placer, rng, rng.integers(3, 6), rng.integers(1, 3), rng.integers(1, 3),
          rng.integers(3, 7), clear_r=0.9)
    return dict(objects=objs + placer.placed[1:], start=start, goal=goal,
                bounds=np.array([[lo[0] - WALL_T, lo[1] - WALL_T, 0.0],
                                 [hi[0] + WALL_T, hi[1] + WALL_T, WALL_H]]))


def _corridor(rng) -> dict:
    L, Wc = rng.uniform(12.0, 18.0), rng.uniform(2.2, 3.0)
    n_doors = int(rng.integers(2, 5))
    fr_lo = np.sort(rng.uniform(0.1, 0.9, n_doors))
    fr_hi = np.sort(rng.uniform(0.1, 0.9, n_doors))
    objs = [_floor((0, 0), (L, Wc))]
    objs += _wall_with_doors((0, 0), (L, 0), fr_lo)
    # One stretch of the far wall is a glass panel (a glazed partition).
    g0, g1 = rng.uniform(0.15, 0.45) * L, None
    g1 = g0 + rng.uniform(2.0, 3.5)
    objs += _wall_with_doors((0, Wc), (g0, Wc), [])
    objs.append(SceneObject('glass', np.array([(g0 + g1) / 2, Wc, 1.1]),
                            np.array([g1 - g0, 0.02, 2.2]), 0.0))
    objs += _wall_with_doors((g1, Wc), (L, Wc), [f for f in fr_hi if f * L > g1 + 1.0])
    objs += _wall_with_doors((0, 0), (0, Wc), [])
    objs += _wall_with_doors((L, 0), (L, Wc), [])
    start = np.array([0.8, Wc / 2, 0.0, 0.0])
    goal = np.array([L - 0.8, Wc / 2, 0.0])
    # Clutter and people along the corridor, keeping a lane of ~1 m somewhere.
    placer = _Placer(rng, (1.5, 0.15), (L - 1.5, Wc - 0.15), [start, goal], gap=1.2)
    for _ in range(int(rng.integers(2, 5))):
        side = rng.choice([0.35, Wc - 0.35])
        for _ in range(20):
            x = rng.uniform(2.0, L - 2.0)
            size = rng.uniform((0.25, 0.25, 0.2), (0.5, 0.45, 0.9))
            obj = SceneObject(str(rng.choice(['clutter', 'furniture'])),
                              np.array([x, side, size[2] / 2]), size, 0.0)
            if placer._ok(obj, 1.0):
                placer.placed.append(obj)
                break
    for _ in range(int(rng.integers(1, 3))):
        _person(placer, rng, clear_r=1.0)
    return dict(objects=objs + placer.placed, start=start, goal=goal,
                bounds=np.array([[-WALL_T, -WALL_T, 0.0], [L + WALL_T, Wc + WALL_T, WALL_H]]))


def _office(rng) -> dict:
    W, D = rng.uniform(10.0, 14.0), rng.uniform(8.0, 11.0)
    lo, hi = np.array([0.0, 0.0]), np.array([W, D])
    objs = [_floor(lo - WALL_T, hi + WALL_T)]
    fr = rng.uniform(0.3, 0.7)
    objs += _wall_with_doors((0, 0), (W, 0), [fr])
    objs.append(_door_panel((0, 0), (W, 0), fr, rng))
    objs += _wall_with_doors((W, 0), (W, D), [])
    objs += _wall_with_doors((W, D), (0, D), [])
    objs += _wall_with_doors((0, D), (0, 0), [])
    start = np.array([0.9, 0.9, 0.0, math.pi / 4])
    goal = np.array([W - 0.9, D - 0.9, 0.0])
    # Stairs up in one corner: a flight of steps (class stairs).
    n_steps, step_d, step_h, sw = 6, 0.3, 0.17, 1.2
    sx = W - 0.1 - n_steps * step_d
    for k in range(n_steps):
        h = (k + 1) * step_h
        objs.append(SceneObject('stairs', np.array([sx + (k + 0.5) * step_d, 0.1 + sw / 2, h / 2]),
                                np.array([step_d, sw, h]), 0.0))
    stairs_box = SceneObject('stairs', np.array([sx + n_steps * step_d / 2, 0.1 + sw / 2, 0.5]),
                             np.array([n_steps * step_d, sw, 1.0]), 0.0)
    placer = _Placer(rng, lo + 0.2, hi - 0.2, [start, goal], gap=1.1)
    placer.placed.append(stairs_box)
    # Desk islands on a jittered grid, with chairs.
    for gx in np.linspace(0.25, 0.75, 3) * W:
        for gy in np.linspace(0.35, 0.7, 2) * D:
            c = np.array([gx, gy]) + rng.normal(0, 0.3, 2)
            size = np.array([rng.uniform(1.4, 1.8), rng.uniform(0.7, 0.9), 0.75])
            obj = SceneObject('furniture', np.array([c[0], c[1], 0.375]), size, 0.0)
            if placer._ok(obj, 1.0):
                placer.placed.append(obj)
    # A glass partition or two.
    for _ in range(int(rng.integers(1, 3))):
        placer.place('glass', (rng.uniform(1.5, 2.5), 0.02, 2.0), clear_r=1.0)
    for _ in range(int(rng.integers(2, 4))):
        _person(placer, rng, clear_r=1.0)
    for _ in range(int(rng.integers(3, 7))):
        placer.place('clutter', rng.uniform((0.15, 0.15, 0.1), (0.45, 0.45, 0.5)), snap_yaw=False,
                     clear_r=1.0, gap=0.8)
    return dict(objects=objs + placer.placed[1:], start=start, goal=goal,
                bounds=np.array([[lo[0] - WALL_T, lo[1] - WALL_T, 0.0],
                                 [hi[0] + WALL_T, hi[1] + WALL_T, WALL_H]]))


def _hall(rng) -> dict:
    """A hall split by a partition wall with a narrow doorway on the line from start to goal
    and a wide opening at one end.

    Built for the question active perception answers: the doorway (1.2-1.4 m) is open to a
    robot that knows the partition's faces to a few cm, and closed to one whose map holds
    them at the prior's uncertainty (the A* grid's risk inflation of an unobserved wall
    Gaussian is ~0.5 m on each side); the way round by the end opening is 1.4-1.8x as long.
    Start and goal lie up to 3.5-4 m either side of the doorway, the start facing it.
    """
    W, D = rng.uniform(10.0, 12.0), rng.uniform(7.0, 9.0)
    lo, hi = np.array([0.0, 0.0]), np.array([W, D])
    xp = rng.uniform(0.45, 0.55) * W                      # the partition's x
    open_w, gap_w = rng.uniform(2.6, 3.0), rng.uniform(1.2, 1.4)
    y_line = rng.uniform(1.6, 2.4)                        # start and goal y (from the closed end)
    y_gap = y_line + rng.uniform(-0.3, 0.3)
    flip = bool(rng.integers(2))                          # the end opening at y = D or y = 0
    fy = (lambda y: D - y) if flip else (lambda y: y)
    objs = [_floor(lo - WALL_T, hi + WALL_T)]
    objs += _wall_with_doors((0, 0), (W, 0), [])
    objs += _wall_with_doors((W, 0), (W, D), [])
    objs += _wall_with_doors((W, D), (0, D), [])
    objs += _wall_with_doors((0, D), (0, 0), [])
    p_len = D - open_w
    objs += _wall_with_doors((xp, fy(0.0)), (xp, fy(p_len)), [y_gap / p_len], width=gap_w)
    # 1.2 m off the end walls: outside the A* grid's inflation of their unobserved prior
    start = np.array([max(xp - rng.uniform(3.5, 4.0), 1.2), fy(y_line), 0.0, 0.0])
    goal = np.array([min(xp + rng.uniform(3.5, 4.0), W - 1.2),
                     fy(y_line + rng.uniform(-0.4, 0.4)), 0.0])
    # Furniture and people away from the straight line through the doorway and the
    # way round, so the two routes stay what they are.
    line = [start[:2] + t * (goal[:2] - start[:2]) for t in np.linspace(0, 1, 12)]
    end = np.array([xp, fy(D - open_w / 2)])
    detour = [a + t * (b - a) for a, b in ((start[:2], end), (end, goal[:2]))
              for t in np.linspace(0, 1, 8)]
    partition = [np.array([xp, y]) for y in np.arange(0.0, D, 0.3)]
    placer = _Placer(rng, lo + 0.2, hi - 0.2, line + detour + partition, gap=1.0)
    _fill(placer, rng, rng.integers(2, 4), rng.integers(1, 3), 0, rng.integers(2, 5), clear_r=1.0)
    return dict(objects=objs + placer.placed, start=start, goal=goal,
                bounds=np.array([[lo[0] - WALL_T, lo[1] - WALL_T, 0.0],
                                 [hi[0] + WALL_T, hi[1] + WALL_T, WALL_H]]))


_GENERATORS = {'room': _room, 'corridor': _corridor, 'office': _office, 'hall': _hall}


def make_scene(kind: str = 'room', seed: int = 0, splat_density: float = 150.0,
               classes: Optional[Dict[str, float]] = None) -> Scene:
    """A procedural indoor scene of the given kind, deterministic in ``seed``.

    Object labels (wall, floor, door, furniture, person, glass, stairs, clutter)
    resolve to the class table's classes through its aliases (default: the
    labeller's config/semantics.yaml), e.g. floor and door to wall there.
    """
    if kind not in _GENERATORS:
        raise ValueError(f'unknown scene kind {kind!r}; choose one of {", ".join(KINDS)}')
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), KINDS.index(kind)]))
    g = _GENERATORS[kind](rng)
    aliases = {}
    if classes is None:
        classes, aliases = load_class_config()
    scene = Scene(kind=kind, seed=int(seed), objects=g['objects'], classes=dict(classes),
                  start=g['start'], goal=g['goal'], bounds=g['bounds'],
                  splat_density=splat_density, aliases=aliases)
    for o in scene.objects:
        scene.class_of(o.label)   # every label resolves (or the table lacks unknown)
    return scene
