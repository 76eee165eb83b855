"""Semantic labelling of a Gaussian map and the class -> kappa rule (issue 5, paper section IV-D).

- :class:`ClassTable`: ``config/semantics.yaml`` (id, name, aliases, kappa; the
  confidence rule that moves kappa toward the unknown class's value).
- :meth:`SemanticLabeler.label_boxes`: 3D annotations (oriented boxes): each
  Gaussian whose mean lies in a box gets its class (the smallest box when
  boxes overlap), the rest ``unknown``.
- :meth:`SemanticLabeler.integrate_label_image`: 2D class-id images aligned
  with the depth image. The map is rendered from the view (the shared
  renderer's depth-tested (pixel, Gaussian) pairs, at ``label_width`` x
  ``label_height``), pairs whose Gaussian disagrees with the measured depth are
  dropped, and each Gaussian receives one vote per view, split over the classes
  of the pixels it covers (weights T*alpha). Votes are the counts of a
  Dirichlet posterior over the Gaussian's class distribution (prior
  ``prior_strength`` per class). :meth:`SemanticLabeler.result` gives
  class = the most probable, confidence = the posterior probability that it
  is the most probable (Monte Carlo over the Dirichlet, fixed seed).
"""
from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from semsafe_ros.map.gaussians import GaussianMap, quat_to_rotmat


def default_class_table_path() -> str:
    """config/semantics.yaml of the source tree, else of the installed package share."""
    here = Path(__file__).resolve().parents[2] / 'config' / 'semantics.yaml'
    if here.exists():
        return str(here)
    share = Path(sys.prefix) / 'share' / 'semsafe_ros' / 'config' / 'semantics.yaml'
    if share.exists():
        return str(share)
    raise FileNotFoundError(f'semantics.yaml not found at {here} or {share}')


def _norm(name: str) -> str:
    return ' '.join(str(name).strip().lower().replace('_', ' ').replace('-', ' ').split())


@dataclass
class SemanticClass:
    id: int
    name: str
    kappa: float
    aliases: List[str] = field(default_factory=list)


class ClassTable:
    """Class ids, names and risk weights, and the confidence rule."""

    def __init__(self, classes: Sequence[SemanticClass], unknown_id: int = 0,
                 confidence_floor: float = 0.0):
        self.classes = list(classes)
        if not self.classes:
            raise ValueError('class table is empty')
        self.ids = np.array([c.id for c in self.classes], dtype=np.int64)
        if len(set(self.ids.tolist())) != len(self.ids):
            raise ValueError(f'class table has duplicate ids: {self.ids.tolist()}')
        if (self.ids < 0).any():
            raise ValueError('class ids must be >= 0 (-1 means unlabelled)')
        self.kappas = np.array([c.kappa for c in self.classes], dtype=np.float64)
        if not (np.isfinite(self.kappas).all() and (self.kappas > 0).all()):
            raise ValueError(f'kappa must be finite and > 0, got {self.kappas.tolist()}')
        if unknown_id not in set(self.ids.tolist()):
            raise ValueError(f'unknown_id {unknown_id} is not in the class table')
        if not 0.0 <= confidence_floor < 1.0:
            raise ValueError(f'confidence_floor must be in [0, 1), got {confidence_floor}')
        self.unknown_id = int(unknown_id)
        self.confidence_floor = float(confidence_floor)
        self._lut = np.full(int(self.ids.max()) + 1, -1, np.int64)  # id -> column
        self._lut[self.ids] = np.arange(len(self.ids))
        self._names: Dict[str, int] = {}
        for c in self.classes:
            for n in [c.name] + list(c.aliases):
                self._names.setdefault(_norm(n), c.id)

    # ---- construction ----------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict, source: str = '<dict>') -> 'ClassTable':
        try:
            classes = [SemanticClass(int(c['id']), str(c['name']), float(c['kappa']),
                                     [str(a) for a in c.get('aliases', []) or []])
                       for c in d['classes']]
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f'{source}: each class needs id, name and kappa ({e})') from None
        return cls(classes, int(d.get('unknown_id', 0)), float(d.get('confidence_floor', 0.0)))

    @classmethod
    def from_yaml(cls, path: str) -> 'ClassTable':
        import yaml
        if not os.path.isfile(path):
            raise FileNotFoundError(f'class table {path!r} not found')
        with open(path) as f:
            try:
                d = yaml.safe_load(f)
            except yaml.YAMLError as e:   # one line that says where, not a parser traceback
                mark = getattr(e, 'problem_mark', None)
                where = f' (line {mark.line + 1}, column {mark.column + 1})' if mark else ''
                raise ValueError(f'{path}: not valid YAML{where}: '
                                 f'{getattr(e, "problem", None) or e}') from None
        if not isinstance(d, dict):
            raise ValueError(f'{path}: expected a mapping with a "classes" list')
        return cls.from_dict(d, path)

    @classmethod
    def default(cls) -> 'ClassTable':
        return cls.from_yaml(default_class_table_path())

    # ---- lookups -----------------------------------------------------------
    def __len__(self) -> int:
        return len(self.classes)

    @property
    def unknown_column(self) -> int:
        return int(self._lut[self.unknown_id])

    def column(self, class_id) -> np.ndarray:
        """Column index of each class id, -1 for ids not in the table."""
        cid = np.asarray(class_id, dtype=np.int64)
        ok = (cid >= 0) & (cid < len(self._lut))
        return np.where(ok, self._lut[np.clip(cid, 0, len(self._lut) - 1)], -1)

    def id_for_label(self, label) -> int:
        """Class id of an annotation label (name or alias, case-insensitive); unknown if none."""
        if isinstance(label, (int, np.integer)):
            return int(label) if self.column(label) >= 0 else self.unknown_id
        return self._names.get(_norm(label), self.unknown_id)

    def name(self, class_id: int) -> str:
        col = int(self.column(class_id))
        return self.classes[col].name if col >= 0 else 'unlabelled'

    def kappa(self, class_id, confidence=1.0) -> np.ndarray:
        """kappa of each class id held with ``confidence``, moved toward the unknown value."""
        col = self.column(class_id)
        k_u = self.kappas[self.unknown_column]
        k_c = np.where(col >= 0, self.kappas[np.maximum(col, 0)], k_u)
        c = np.nan_to_num(np.asarray(confidence, dtype=np.float64), nan=0.0)
        w = np.clip((c - self.confidence_floor) / (1.0 - self.confidence_floor), 0.0, 1.0)
        return k_u + w * (k_c - k_u)

    def apply(self, gmap: GaussianMap, class_id, confidence) -> GaussianMap:
        """A copy of ``gmap`` carrying class_id, confidence and the resulting kappa."""
        out = gmap.copy()
        out.class_id = np.asarray(class_id, dtype=np.int32)
        out.confidence = np.asarray(confidence, dtype=np.float64)
        out.kappa = self.kappa(out.class_id, out.confidence)
        out.invalidate()
        return out


# ---- boxes -------------------------------------------------------------------
@dataclass
class OrientedBox:
    class_id: int
    center: np.ndarray   # (3,)
    size: np.ndarray     # (3,) full edge lengths in the box frame
    rotation: np.ndarray  # (3, 3) box-to-world
    confidence: float = 1.0
    label: str = ''


def parse_boxes(data, table: ClassTable, source: str = '<boxes>') -> List[OrientedBox]:
    """Boxes from JSON data: a list (or ``{"boxes": [...]}``) of objects with ``label`` (or
    ``class_id``), ``center`` [x,y,z], ``size`` [sx,sy,sz] and ``yaw`` [rad, about z] or
    ``quaternion`` [w,x,y,z] (box-to-world); optional ``confidence``."""
    if isinstance(data, dict):
        data = data.get('boxes', data.get('objects'))
    if not isinstance(data, list):
        raise ValueError(f'{source}: expected a list of boxes (or {{"boxes": [...]}})')
    out = []
    for k, b in enumerate(data):
        where = f'{source}: box {k}'
        if not isinstance(b, dict):
            raise ValueError(f'{where}: not an object')
        try:
            center = np.asarray(b['center'], dtype=np.float64).reshape(3)
            size = np.asarray(b['size'], dtype=np.float64).reshape(3)
        except (KeyError, ValueError, TypeError) as e:
            raise ValueError(f'{where}: needs center [3] and size [3] ({e})') from None
        if not (np.isfinite(center).all() and np.isfinite(size).all() and (size > 0).all()):
            raise ValueError(f'{where}: center must be finite and size > 0')
        if 'quaternion' in b:
            q = np.asarray(b['quaternion'], dtype=np.float64).reshape(4)
            if not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
                raise ValueError(f'{where}: bad quaternion {b["quaternion"]}')
            R = quat_to_rotmat((q / np.linalg.norm(q))[None])[0]
        else:
            yaw = float(b.get('yaw', 0.0))
            c, s = np.cos(yaw), np.sin(yaw)
            R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        if 'class_id' in b:
            cid = table.id_for_label(int(b['class_id']))
        elif 'label' in b:
            cid = table.id_for_label(b['label'])
        else:
            raise ValueError(f'{where}: needs a label or a class_id')
        conf = float(b.get('confidence', 1.0))
        if not 0.0 <= conf <= 1.0:
            raise ValueError(f'{where}: confidence must be in [0, 1]')
        out.append(OrientedBox(cid, center, size, R, conf, str(b.get('label', cid))))
    return out


def load_boxes(path: str, table: ClassTable) -> List[OrientedBox]:
    if not os.path.isfile(path):
        raise FileNotFoundError(f'box file {path!r} not found')
    with open(path) as f:
        try:
            data = json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f'{path}: not valid JSON ({e})') from None
    return parse_boxes(data, table, path)


# ---- labeller ----------------------------------------------------------------
class SemanticLabeler:
    """Labels Gaussians from 3D boxes or accumulates 2D class-id images (Dirichlet)."""

    def __init__(self, table: Optional[ClassTable] = None, prior_strength: float = 0.1,
                 label_width: int = 160, label_height: int = 120, depth_tolerance: float = 0.05,
                 samples: int = 256, seed: int = 0):
        self.table = table or ClassTable.default()
        if not prior_strength > 0:
            raise ValueError('prior_strength must be > 0')
        self.prior_strength = float(prior_strength)
        self.label_width, self.label_height = int(label_width), int(label_height)
        self.depth_tolerance = float(depth_tolerance)
        self.samples, self.seed = int(samples), int(seed)
        self.evidence: Optional[np.ndarray] = None   # (N, K) Dirichlet counts (votes)
        self.views = 0

    # ---- 3D annotations ------------------------------------------------------
    def label_boxes(self, gmap: GaussianMap, boxes) -> GaussianMap:
        """Class of the (smallest) box holding each mean; unmatched: unknown, confidence 0."""
        if not isinstance(boxes, list) or (boxes and not isinstance(boxes[0], OrientedBox)):
            boxes = parse_boxes(boxes, self.table)
        n = len(gmap)
        cls = np.full(n, self.table.unknown_id, np.int32)
        conf = np.zeros(n)
        best = np.full(n, np.inf)   # volume of the box that labelled each Gaussian
        for b in boxes:
            local = (gmap.means - b.center) @ b.rotation
            inside = (np.abs(local) <= 0.5 * b.size).all(axis=1)
            vol = float(np.prod(b.size))
            take = inside & (vol < best)
            cls[take], conf[take], best[take] = b.class_id, b.confidence, vol
        return self.table.apply(gmap, cls, conf)

    # ---- 2D class-id images --------------------------------------------------
    def reset(self, n: int) -> None:
        self.evidence = np.zeros((n, len(self.table)))
        self.views = 0

    def integrate_label_image(self, gmap: GaussianMap, class_img: np.ndarray, depth, camera,
                              cam_to_world) -> int:
        """Add one view's votes; returns the number of Gaussians that received evidence.

        ``class_img`` (H, W) integer class ids (mono8/mono16) aligned with ``depth`` (H, W)
        metres (NaN/0 invalid; None skips the depth check) and ``camera``. Pixels whose id is
        not in the class table carry no evidence.
        """
        from semsafe_ros.render.splat import pixel_contributions
        lab = np.asarray(class_img)
        if lab.ndim == 3 and lab.shape[2] == 1:
            lab = lab[:, :, 0]
        if lab.shape != (camera.height, camera.width) or lab.dtype.kind not in 'ui':
            raise ValueError(f'label image must be an integer (H, W) = ({camera.height}, '
                             f'{camera.width}) image, got {lab.dtype} {lab.shape}')
        n = len(gmap)
        if self.evidence is None or len(self.evidence) != n:
            if self.evidence is not None and self.views:
                raise ValueError(f'map changed size ({len(self.evidence)} -> {n}) between label '
                                 'images; call reset() to start over')
            self.reset(n)
        T = np.asarray(cam_to_world, dtype=np.float64)
        cam = camera.scaled(min(self.label_width, camera.width),
                            min(self.label_height, camera.height))
        g, pix, w = pixel_contributions(gmap, cam, T)
        self.views += 1
        if len(g) == 0:
            return 0
        # Low-res pixel -> the full-res pixel at its centre.
        pu, pv = pix % cam.width, pix // cam.width
        u = np.clip(np.rint((pu + 0.5) * camera.width / cam.width - 0.5), 0, camera.width - 1).astype(np.int64)
        v = np.clip(np.rint((pv + 0.5) * camera.height / cam.height - 0.5), 0, camera.height - 1).astype(np.int64)
        col = self.table.column(lab[v, u])
        keep = col >= 0
        if depth is not None:
            D = np.asarray(depth, dtype=np.float64)
            if D.shape != lab.shape:
                raise ValueError(f'depth {D.shape} and label image {lab.shape} differ in size')
            z = ((gmap.means[g] - T[:3, 3]) @ T[:3, :3])[:, 2]
            d = D[v, u]
            keep &= np.isfinite(d) & (d > 0) & (np.abs(z - d) <= self.depth_tolerance + 0.02 * d)
        g, col, w = g[keep], col[keep], w[keep]
        if len(g) == 0:
            return 0
        # One vote per Gaussian and view, split over the classes it covers; faint ones vote less.
        total = np.bincount(g, weights=w, minlength=n)
        share = w / np.maximum(total[g], 1.0)
        np.add.at(self.evidence, (g, col), share)
        return int((total > 0).sum())

    def result(self, gmap: GaussianMap) -> GaussianMap:
        """The map labelled from the accumulated evidence (unseen Gaussians: unknown, 0)."""
        n = len(gmap)
        if self.evidence is None or len(self.evidence) != n:
            raise ValueError('no label evidence for this map: call integrate_label_image first')
        cls, conf = self.posterior(self.evidence)
        return self.table.apply(gmap, self.table.ids[cls].astype(np.int32), conf)

    def posterior(self, evidence: np.ndarray):
        """(column of the most probable class, P(it is the most probable | votes)) per row."""
        ev = np.asarray(evidence, dtype=np.float64)
        alpha = ev + self.prior_strength
        cls = np.argmax(alpha, axis=1)
        seen = ev.sum(axis=1) > 0
        conf = np.zeros(len(ev))
        rng = np.random.default_rng(self.seed)
        idx = np.nonzero(seen)[0]
        for s in range(0, len(idx), 4096):  # chunks bound the memory of the samples
            rows = idx[s:s + 4096]
            G = rng.gamma(alpha[rows][:, None, :], size=(len(rows), self.samples, alpha.shape[1]))
            conf[rows] = (np.argmax(G, axis=2) == cls[rows][:, None]).mean(axis=1)
        cls[~seen] = self.table.unknown_column
        return cls, conf
