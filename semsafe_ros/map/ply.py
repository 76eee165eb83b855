"""INRIA 3DGS PLY read/write with the semsafe semantic and information fields.

Layout (DESIGN.md section 1): ``x y z [nx ny nz] f_dc_0..2 [f_rest_*] opacity
scale_0..2 rot_0..3`` (log-scales, logit opacity, wxyz quaternion), plus the
optional ``class_id confidence kappa info_00 info_01 info_02 info_11 info_12
info_22``. Reads binary (either endianness) and ascii; writes binary little
endian float32 (class_id int32), so read -> write -> read is exact.
"""
from __future__ import annotations

import logging
import os
from typing import List, Tuple

import numpy as np

from .gaussians import INFO_FIELDS, GaussianMap, info_to_matrices, matrices_to_info

log = logging.getLogger(__name__)

_PLY_TYPES = {
    'char': 'i1', 'int8': 'i1', 'uchar': 'u1', 'uint8': 'u1',
    'short': 'i2', 'int16': 'i2', 'ushort': 'u2', 'uint16': 'u2',
    'int': 'i4', 'int32': 'i4', 'uint': 'u4', 'uint32': 'u4',
    'float': 'f4', 'float32': 'f4', 'double': 'f8', 'float64': 'f8',
}
REQUIRED_FIELDS = ['x', 'y', 'z', 'f_dc_0', 'f_dc_1', 'f_dc_2', 'opacity',
             'scale_0', 'scale_1', 'scale_2', 'rot_0', 'rot_1', 'rot_2', 'rot_3']


class PlyError(ValueError):
    """A PLY file that cannot be read as a Gaussian map; the message names the problem."""


def _parse_header(f, path) -> Tuple[str, int, List[Tuple[str, str]], int]:
    first = f.readline()
    if first.strip() != b'ply':
        raise PlyError(f'{path}: not a PLY file (first line {first[:20]!r})')
    fmt, count, props, element = None, None, [], None
    other_elements_before = False
    while True:
        line = f.readline()
        if not line:
            raise PlyError(f'{path}: header has no end_header line')
        words = line.decode('ascii', errors='replace').split()
        if not words or words[0] in ('comment', 'obj_info'):
            continue
        if words[0] == 'format':
            fmt = words[1]
        elif words[0] == 'element':
            element = words[1]
            if element == 'vertex':
                count = int(words[2])
            elif count is None:
                other_elements_before = True
        elif words[0] == 'property' and element == 'vertex':
            if words[1] == 'list':
                raise PlyError(f'{path}: list property {words[-1]!r} in vertex element is not '
                               'supported')
            if words[1] not in _PLY_TYPES:
                raise PlyError(f'{path}: unknown property type {words[1]!r}')
            props.append((words[2], words[1]))
        elif words[0] == 'end_header':
            break
    if fmt not in ('binary_little_endian', 'binary_big_endian', 'ascii'):
        raise PlyError(f'{path}: unsupported PLY format {fmt!r}')
    if count is None:
        raise PlyError(f'{path}: no vertex element')
    if other_elements_before:
        raise PlyError(f'{path}: elements before "vertex" are not supported')
    return fmt, count, props, f.tell()


def read_ply(path: str) -> GaussianMap:
    """Read a 3DGS PLY into a GaussianMap.

    Raises PlyError for a truncated body, missing fields, NaN/inf in the
    geometry, or zero quaternions. Infinite opacity logits are clipped and
    unnormalised quaternions normalised, each with a warning.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f'map file not found: {path}')
    with open(path, 'rb') as f:
        fmt, count, props, offset = _parse_header(f, path)
        names = [p[0] for p in props]
        missing = [n for n in REQUIRED_FIELDS if n not in names]
        if missing:
            raise PlyError(f'{path}: missing required fields {missing}')
        if fmt == 'ascii':
            rows = f.read().split(b'\n')
            rows = [r for r in rows if r.strip()]
            if len(rows) < count:
                raise PlyError(f'{path}: truncated body ({len(rows)} of {count} vertices)')
            try:
                data = np.loadtxt(rows[:count], dtype=np.float64, ndmin=2)
            except ValueError as e:
                raise PlyError(f'{path}: malformed ascii body: {e}') from None
            if data.shape[1] != len(props):
                raise PlyError(f'{path}: rows have {data.shape[1]} values, header names '
                               f'{len(props)}')
            cols = {n: data[:, k] for k, n in enumerate(names)}
        else:
            end = '<' if fmt == 'binary_little_endian' else '>'
            dtype = np.dtype([(n, end + _PLY_TYPES[t]) for n, t in props])
            f.seek(0, os.SEEK_END)
            avail = f.tell() - offset
            need = count * dtype.itemsize
            if avail < need:
                raise PlyError(f'{path}: truncated body ({avail} of {need} bytes, '
                               f'{avail // max(dtype.itemsize, 1)} of {count} vertices)')
            f.seek(offset)
            arr = np.fromfile(f, dtype=dtype, count=count)
            cols = {n: arr[n] for n in names}
    return _map_from_columns(cols, path)


def _stack(cols, keys):
    first = cols[keys[0]]
    out = np.empty((len(first), len(keys)))
    for j, k in enumerate(keys):
        out[:, j] = cols[k]  # one strided read per column, converted in place to float64
    return out


def _map_from_columns(cols, path='<columns>') -> GaussianMap:
    """Build and check a GaussianMap from named columns (PLY or PointCloud2 fields)."""
    means = _stack(cols, ['x', 'y', 'z'])
    log_scales = _stack(cols, ['scale_0', 'scale_1', 'scale_2'])
    quats = _stack(cols, ['rot_0', 'rot_1', 'rot_2', 'rot_3'])
    f_dc = _stack(cols, ['f_dc_0', 'f_dc_1', 'f_dc_2'])
    opacity = np.asarray(cols['opacity'], dtype=np.float64).copy()
    for name, arr in (('x/y/z', means), ('scale_*', log_scales), ('rot_*', quats),
                      ('f_dc_*', f_dc)):
        if np.isfinite(arr.sum()):  # fast path: a finite sum means no NaN/inf anywhere
            continue
        bad = ~np.isfinite(arr).all(axis=1)
        if bad.any():
            raise PlyError(f'{path}: {int(bad.sum())} Gaussians have NaN/inf in {name} '
                           f'(first at row {int(np.argmax(bad))})')
    if np.isnan(opacity).any():
        raise PlyError(f'{path}: {int(np.isnan(opacity).sum())} Gaussians have NaN opacity')
    if np.isinf(opacity).any():
        log.warning('%s: %d infinite opacity logits clipped to +-20', path,
                    int(np.isinf(opacity).sum()))
        opacity = np.clip(opacity, -20.0, 20.0)
    qn = np.sqrt(np.einsum('ij,ij->i', quats, quats))
    if (qn < 1e-12).any():
        raise PlyError(f'{path}: {int((qn < 1e-12).sum())} zero quaternions '
                       f'(first at row {int(np.argmax(qn < 1e-12))})')
    if np.abs(qn - 1.0).max(initial=0.0) > 1e-3:
        log.warning('%s: %d unnormalised quaternions normalised', path,
                    int((np.abs(qn - 1.0) > 1e-3).sum()))
        quats = quats / qn[:, None]
    rest_keys = sorted((k for k in cols if k.startswith('f_rest_')),
                       key=lambda k: int(k.rsplit('_', 1)[1]))
    optional = {}
    if rest_keys:
        optional['f_rest'] = _stack(cols, rest_keys)
    if all(k in cols for k in ('nx', 'ny', 'nz')):
        optional['normals'] = _stack(cols, ['nx', 'ny', 'nz'])
    if 'class_id' in cols:
        optional['class_id'] = np.asarray(cols['class_id']).astype(np.int32)
    for k in ('confidence', 'kappa'):
        if k in cols:
            v = np.asarray(cols[k], dtype=np.float64)
            if not np.isfinite(v).all():
                raise PlyError(f'{path}: non-finite values in {k}')
            optional[k] = v
    if 'kappa' in optional and (optional['kappa'] <= 0).any():
        raise PlyError(f'{path}: kappa must be > 0 ({int((optional["kappa"] <= 0).sum())} rows '
                       'are not)')
    present = [k in cols for k in INFO_FIELDS]
    if any(present):
        if not all(present):
            raise PlyError(f'{path}: partial information fields; need all of {INFO_FIELDS}')
        info6 = _stack(cols, INFO_FIELDS)
        if not np.isfinite(info6).all():
            raise PlyError(f'{path}: non-finite values in info_* fields')
        optional['info'] = info_to_matrices(info6)
    return GaussianMap(means=means, quats=quats, log_scales=log_scales,
                       opacity_logits=opacity, f_dc=f_dc, **optional)


def map_columns(gmap: GaussianMap):
    """The map as an ordered list of (field name, 1-D array, numpy dtype) in PLY order.

    Shared by the PLY writer and the PointCloud2 encoder so both use one layout.
    """
    cols = [('x', gmap.means[:, 0]), ('y', gmap.means[:, 1]), ('z', gmap.means[:, 2])]
    if gmap.normals is not None:
        cols += [(f'n{a}', gmap.normals[:, k]) for k, a in enumerate('xyz')]
    cols += [(f'f_dc_{k}', gmap.f_dc[:, k]) for k in range(3)]
    if gmap.f_rest is not None:
        cols += [(f'f_rest_{k}', gmap.f_rest[:, k]) for k in range(gmap.f_rest.shape[1])]
    cols += [('opacity', gmap.opacity_logits)]
    cols += [(f'scale_{k}', gmap.log_scales[:, k]) for k in range(3)]
    cols += [(f'rot_{k}', gmap.quats[:, k]) for k in range(4)]
    out = [(n, v, np.float32) for n, v in cols]
    if gmap.class_id is not None:
        out.append(('class_id', gmap.class_id, np.int32))
    if gmap.confidence is not None:
        out.append(('confidence', gmap.confidence, np.float32))
    if gmap.kappa is not None:
        out.append(('kappa', gmap.kappa, np.float32))
    if gmap.info is not None:
        info6 = matrices_to_info(gmap.info)
        out += [(n, info6[:, k], np.float32) for k, n in enumerate(INFO_FIELDS)]
    return out


def to_structured(gmap: GaussianMap, endian: str = '<') -> np.ndarray:
    """The map as one packed numpy structured array (PLY and PointCloud2 body)."""
    cols = map_columns(gmap)
    dtype = np.dtype([(n, np.dtype(t).newbyteorder(endian)) for n, _, t in cols])
    arr = np.empty(len(gmap), dtype=dtype)
    for n, v, _ in cols:
        arr[n] = v
    return arr


_NP_TO_PLY = {'f4': 'float', 'i4': 'int', 'f8': 'double', 'u1': 'uchar'}


def write_ply(path: str, gmap: GaussianMap) -> None:
    """Write binary little-endian PLY (atomically: temp file, then rename)."""
    arr = to_structured(gmap, '<')
    header = ['ply', 'format binary_little_endian 1.0', 'comment written by semsafe_ros',
              f'element vertex {len(gmap)}']
    for name in arr.dtype.names:
        header.append(f'property {_NP_TO_PLY[arr.dtype[name].str[1:]]} {name}')
    header.append('end_header')
    path = os.fspath(path)
    tmp = path + '.tmp'
    with open(tmp, 'wb') as f:
        f.write(('\n'.join(header) + '\n').encode('ascii'))
        arr.tofile(f)
    os.replace(tmp, path)


def columns_from_structured(arr: np.ndarray) -> dict:
    return {n: arr[n] for n in arr.dtype.names}

