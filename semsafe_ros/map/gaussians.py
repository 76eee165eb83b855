"""The attributed Gaussian map: a struct of numpy arrays (DESIGN.md section 1).

Every other part of semsafe_ros reads the map through this class. Arrays are
float64 (float32 on disk and on the wire) and C-contiguous, so
``torch.from_numpy`` views them without a copy.

Derived quantities (opacity, rotation matrices, geometric and positional
covariances) are computed vectorised and cached; code that edits the arrays
in place calls :meth:`GaussianMap.invalidate` afterwards.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Dict, Optional

import numpy as np

# SH degree-0 constant: colour = 0.5 + SH_C0 * f_dc (INRIA 3DGS convention).
SH_C0 = 0.28209479177387814

# Order of the six unique entries of the symmetric 3x3 information matrix.
INFO_FIELDS = ('info_00', 'info_01', 'info_02', 'info_11', 'info_12', 'info_22')
_INFO_INDEX = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))

UNLABELLED = -1  # class_id of a Gaussian no labeller has seen


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # overflow-free logistic


def logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(p, 1e-7, 1.0 - 1e-7)
    return np.log(p) - np.log1p(-p)


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (w, x, y, z) -> (N, 3, 3) rotation matrices."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices -> (N, 4) unit quaternions (w, x, y, z), w >= 0."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    # Shepperd's method: pick the largest of the four squared components per row.
    cand = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22,
                     1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=1)
    k = np.argmax(cand, axis=1)
    s = np.sqrt(np.maximum(cand[np.arange(len(k)), k], 1e-12)) * 2.0
    q = np.empty((R.shape[0], 4))
    r21_12, r02_20, r10_01 = R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]
    r01_10, r02p20, r12p21 = R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1]
    rows = [
        (0.25 * s, r21_12 / s, r02_20 / s, r10_01 / s),
        (r21_12 / s, 0.25 * s, r01_10 / s, r02p20 / s),
        (r02_20 / s, r01_10 / s, 0.25 * s, r12p21 / s),
        (r10_01 / s, r02p20 / s, r12p21 / s, 0.25 * s),
    ]
    for case, comps in enumerate(rows):
        sel = k == case
        for j in range(4):
            q[sel, j] = comps[j][sel]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def info_to_matrices(info6: np.ndarray) -> np.ndarray:
    """(N, 6) upper-triangle entries in INFO_FIELDS order -> (N, 3, 3) symmetric."""
    H = np.empty((info6.shape[0], 3, 3))
    for k, (a, b) in enumerate(_INFO_INDEX):
        H[:, a, b] = info6[:, k]
        H[:, b, a] = info6[:, k]
    return H


def matrices_to_info(H: np.ndarray) -> np.ndarray:
    """(N, 3, 3) -> (N, 6) upper-triangle entries in INFO_FIELDS order."""
    return np.stack([H[:, a, b] for a, b in _INFO_INDEX], axis=1)


def regularised_inverse(H: np.ndarray, reg: float, unique: bool = False) -> np.ndarray:
    """(N, 3, 3) (H_i + reg I)^-1 of symmetric positive semi-definite H_i (their upper
    triangles are read), reg > 0, vectorised; with ``unique`` its (N, 6) unique entries
    (00, 01, 02, 11, 12, 22). By the Cholesky factor L and L^-1: backward stable, as LAPACK's
    inverse (the adjugate loses ~cond x eps more where a large H_i has a weak direction),
    and several times faster than numpy's batched inverse, which calls LAPACK once per 3 x 3
    (scripts/bench_prior_inverse.py). Raises ValueError where H_i + reg I is not positive
    definite (NaN included)."""
    H = np.asarray(H, dtype=np.float64).reshape(-1, 9)
    with np.errstate(invalid='ignore', divide='ignore'):
        l00 = np.sqrt(H[:, 0] + reg)
        l10 = H[:, 1] / l00
        l20 = H[:, 2] / l00
        l11 = np.sqrt(H[:, 4] + reg - l10 * l10)
        l21 = (H[:, 5] - l20 * l10) / l11
        l22 = np.sqrt(H[:, 8] + reg - l20 * l20 - l21 * l21)
    if not ((l00 > 0) & (l11 > 0) & (l22 > 0)).all():
        raise ValueError('regularised_inverse: H + reg I is not positive definite')
    m00, m11, m22 = 1.0 / l00, 1.0 / l11, 1.0 / l22      # M = L^-1, lower triangular
    m10 = -l10 * m00 * m11
    m21 = -l21 * m11 * m22
    m20 = -(l20 * m00 + l21 * m10) * m22
    out = np.empty((len(H), 6))                           # (L L^T)^-1 = M^T M
    out[:, 0] = m00 * m00 + m10 * m10 + m20 * m20
    out[:, 1] = m10 * m11 + m20 * m21
    out[:, 2] = m20 * m22
    out[:, 3] = m11 * m11 + m21 * m21
    out[:, 4] = m21 * m22
    out[:, 5] = m22 * m22
    return out if unique else out[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(-1, 3, 3)


@dataclass
class PositionUncertainty:
    """How the epistemic position covariance Sigma_pos is formed (DESIGN.md section 1).

    Gaussians with accumulated information H_i get ``noise_var * (H_i + reg I)^-1``;
    a map without information (a prior PLY) gets ``prior_var * I`` (0 by default).

    The information the project accumulates (``render.information``) is already
    whitened by the sensor noise, ``J^T Sigma_noise^-1 J`` in 1/m^2, so noise_var
    is 1 and ``reg`` is the prior information 1/sigma_prior^2: a Gaussian no view
    has informed yet has a position std of 1/sqrt(reg) = 1 cm by default. Use
    noise_var = sigma_n^2 only with an unwhitened H (plain J^T J).
    """

    noise_var: float = 1.0    # sigma_n^2: 1 for whitened information (the project's H_i)
    reg: float = 1.0e4        # lambda [1/m^2]: prior information, keeps (H + lambda I) invertible
    prior_var: float = 0.0    # Sigma_pos of a map loaded without information [m^2]

    def __post_init__(self):
        if not (self.noise_var >= 0 and self.reg > 0 and self.prior_var >= 0):
            raise ValueError(f'invalid PositionUncertainty {self}: need noise_var >= 0, reg > 0, '
                             'prior_var >= 0')


@dataclass
class GaussianMap:
    """Struct-of-arrays attributed 3D Gaussian map.

    Required arrays (N rows): ``means`` (N,3), ``quats`` (N,4) unit wxyz,
    ``log_scales`` (N,3), ``opacity_logits`` (N,), ``f_dc`` (N,3).
    Optional (None when absent): ``f_rest`` (N,K) higher SH bands, ``normals``
    (N,3), ``class_id`` (N,) int32, ``confidence`` (N,), ``kappa`` (N,),
    ``info`` (N,3,3) symmetric PSD accumulated position information H_i.
    """

    means: np.ndarray
    quats: np.ndarray
    log_scales: np.ndarray
    opacity_logits: np.ndarray
    f_dc: np.ndarray
    f_rest: Optional[np.ndarray] = None
    normals: Optional[np.ndarray] = None
    class_id: Optional[np.ndarray] = None
    confidence: Optional[np.ndarray] = None
    kappa: Optional[np.ndarray] = None
    info: Optional[np.ndarray] = None
    _cache: Dict[str, np.ndarray] = field(default_factory=dict, repr=False, compare=False)

    _REQUIRED = ('means', 'quats', 'log_scales', 'opacity_logits', 'f_dc')
    _SHAPES = {'means': (3,), 'quats': (4,), 'log_scales': (3,), 'opacity_logits': (),
               'f_dc': (3,), 'normals': (3,), 'class_id': (), 'confidence': (), 'kappa': (),
               'info': (3, 3)}

    def __post_init__(self):
        for f in fields(self):
            if f.name.startswith('_'):
                continue
            v = getattr(self, f.name)
            if v is None:
                continue
            dtype = np.int32 if f.name == 'class_id' else np.float64
            setattr(self, f.name, np.ascontiguousarray(v, dtype=dtype))
        n = self.means.shape[0] if self.means.ndim >= 1 else -1
        for name in self.array_names():
            v = getattr(self, name)
            if v is None:
                continue
            want = self._SHAPES.get(name)
            if v.shape[0] != n or (want is not None and v.shape[1:] != want):
                raise ValueError(f'GaussianMap.{name} has shape {v.shape}, expected ({n}, '
                                 f'{", ".join(map(str, want or ("K",)))})')
            if name == 'f_rest' and v.ndim != 2:
                raise ValueError(f'GaussianMap.f_rest must be (N, K), got {v.shape}')

    # ---- construction -------------------------------------------------
    @classmethod
    def empty(cls) -> 'GaussianMap':
        return cls(np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros(0),
                   np.zeros((0, 3)))

    @classmethod
    def from_covariances(cls, means, covariances, opacity=None, rgb=None, **optional):
        """Build a map from means and full 3x3 covariances (eigendecomposed)."""
        means = np.asarray(means, dtype=np.float64).reshape(-1, 3)
        cov = np.asarray(covariances, dtype=np.float64).reshape(-1, 3, 3)
        evals, evecs = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
        evecs[np.linalg.det(evecs) < 0, :, 0] *= -1  # proper rotations only
        n = means.shape[0]
        opacity = np.full(n, 0.99) if opacity is None else np.broadcast_to(opacity, (n,))
        rgb = np.full((n, 3), 0.5) if rgb is None else np.broadcast_to(rgb, (n, 3))
        return cls(means=means, quats=rotmat_to_quat(evecs),
                   log_scales=0.5 * np.log(np.maximum(evals, 1e-20)),
                   opacity_logits=logit(np.asarray(opacity, dtype=np.float64)),
                   f_dc=(np.asarray(rgb, dtype=np.float64) - 0.5) / SH_C0, **optional)

    @classmethod
    def array_names(cls):
        return [f.name for f in fields(cls) if not f.name.startswith('_')]

    # ---- basic container behaviour -------------------------------------
    def __len__(self) -> int:
        return int(self.means.shape[0])

    def invalidate(self) -> None:
        """Drop cached derived arrays; call after editing arrays in place."""
        self._cache.clear()

    def copy(self) -> 'GaussianMap':
        return GaussianMap(**{n: (None if getattr(self, n) is None else getattr(self, n).copy())
                              for n in self.array_names()})

    def subset(self, index) -> 'GaussianMap':
        """Rows selected by a boolean mask or an index array."""
        return GaussianMap(**{n: (None if getattr(self, n) is None else getattr(self, n)[index])
                              for n in self.array_names()})

    def concatenate(self, other: 'GaussianMap') -> 'GaussianMap':
        """This map followed by ``other``; optional arrays absent on one side get defaults."""
        out = {}
        for n in self.array_names():
            a, b = getattr(self, n), getattr(other, n)
            if a is None and b is None:
                out[n] = None
                continue
            if n == 'f_rest' and (a is None or b is None or a.shape[1] != b.shape[1]):
                out[n] = None  # different SH degrees: keep the common degree-0 part
                continue
            a = self._default(n, len(self)) if a is None else a
            b = other._default(n, len(other)) if b is None else b
            out[n] = np.concatenate([a, b], axis=0)
        return GaussianMap(**out)

    @staticmethod
    def _default(name: str, n: int) -> np.ndarray:
        if name == 'class_id':
            return np.full(n, UNLABELLED, dtype=np.int32)
        if name in ('confidence',):
            return np.zeros(n)
        if name == 'kappa':
            return np.ones(n)
        if name == 'info':
            return np.zeros((n, 3, 3))
        if name == 'normals':
            return np.zeros((n, 3))
        raise KeyError(name)

    # ---- derived quantities --------------------------------------------
    def _cached(self, key, fn):
        if key not in self._cache:
            self._cache[key] = fn()
        return self._cache[key]

    @property
    def opacity(self) -> np.ndarray:
        return self._cached('opacity', lambda: sigmoid(self.opacity_logits))

    @property
    def scales(self) -> np.ndarray:
        return self._cached('scales', lambda: np.exp(self.log_scales))

    @property
    def rgb(self) -> np.ndarray:
        return np.clip(0.5 + SH_C0 * self.f_dc, 0.0, 1.0)

    @property
    def rotations(self) -> np.ndarray:
        return self._cached('rotations', lambda: quat_to_rotmat(self.quats))

    def kappa_or_ones(self) -> np.ndarray:
        """Semantic risk weights; a geometry-only map has kappa = 1 everywhere."""
        return np.ones(len(self)) if self.kappa is None else self.kappa

    def info_or_zeros(self) -> np.ndarray:
        return np.zeros((len(self), 3, 3)) if self.info is None else self.info

    def geometric_covariance(self) -> np.ndarray:
        """Sigma_geo = R diag(exp(2 log_s)) R^T, (N, 3, 3)."""
        def compute():
            R = self.rotations
            return np.einsum('nij,nj,nkj->nik', R, np.exp(2.0 * self.log_scales), R)
        return self._cached('cov_geo', compute)

    def position_covariance(self, model: PositionUncertainty = PositionUncertainty()) -> np.ndarray:
        """Sigma_pos, (N, 3, 3): from the information H_i, or the prior when the map has none."""
        key = ('cov_pos', model.noise_var, model.reg, model.prior_var)

        def compute():
            n = len(self)
            if self.info is None:
                return np.broadcast_to(model.prior_var * np.eye(3), (n, 3, 3)).copy()
            return model.noise_var * regularised_inverse(self.info, model.reg)
        return self._cached(key, compute)

    def opacity_mask(self, opacity_min: float) -> np.ndarray:
        """Gaussians that count as obstacles (opacity >= opacity_min)."""
        return self.opacity >= opacity_min

    def bounds(self):
        """(min, max) corners of the means; zeros for an empty map."""
        if len(self) == 0:
            return np.zeros(3), np.zeros(3)
        return self.means.min(axis=0), self.means.max(axis=0)

    def to_torch(self, device=None, dtype=None) -> dict:
        """Arrays as torch tensors (views of the numpy memory on CPU with float64)."""
        import torch  # local: the map itself must not need torch
        out = {}
        for n in self.array_names():
            v = getattr(self, n)
            if v is None:
                continue
            t = torch.from_numpy(v)
            if dtype is not None and t.is_floating_point():
                t = t.to(dtype)
            out[n] = t.to(device) if device is not None else t
        return out

    def validate(self) -> None:
        """Raise ValueError naming the first problem (non-finite values, bad quaternions)."""
        for n in self.array_names():
            v = getattr(self, n)
            if v is None or v.size == 0 or v.dtype.kind != 'f':
                continue
            bad = ~np.isfinite(v)
            if bad.any():
                row = int(np.argwhere(bad)[0][0])
                raise ValueError(f'GaussianMap.{n} has {int(bad.sum())} non-finite values '
                                 f'(first at Gaussian {row})')
        qn = np.linalg.norm(self.quats, axis=1)
        if len(self) and (qn < 1e-12).any():
            raise ValueError(f'GaussianMap.quats has {int((qn < 1e-12).sum())} zero quaternions '
                             f'(first at Gaussian {int(np.argmax(qn < 1e-12))})')
        if self.kappa is not None and len(self) and (self.kappa <= 0).any():
            raise ValueError('GaussianMap.kappa must be > 0 (smaller = more hazardous)')
