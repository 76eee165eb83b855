"""The Gaussian map as a PointCloud2 body: field layout and bytes, no ROS imports.

The same field names as the PLY (see ply.map_columns). ``ros/convert.py``
wraps the result into a ``sensor_msgs/PointCloud2``; tests and tools that
have no ROS use these functions directly.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List

import numpy as np

from .gaussians import GaussianMap
from .ply import REQUIRED_FIELDS, _map_from_columns, to_structured

# sensor_msgs/PointField datatype constants
POINTFIELD_DTYPES = {1: 'i1', 2: 'u1', 3: 'i2', 4: 'u2', 5: 'i4', 6: 'u4', 7: 'f4', 8: 'f8'}
_DTYPE_TO_POINTFIELD = {v: k for k, v in POINTFIELD_DTYPES.items()}


@dataclass
class CloudField:
    name: str
    offset: int
    datatype: int
    count: int = 1


@dataclass
class CloudBody:
    fields: List[CloudField]
    point_step: int
    width: int
    data: bytes
    is_bigendian: bool = False


def encode_cloud(gmap: GaussianMap) -> CloudBody:
    """GaussianMap -> packed little-endian PointCloud2 body (height 1, dense)."""
    arr = to_structured(gmap, '<')
    fields = [CloudField(n, arr.dtype.fields[n][1], _DTYPE_TO_POINTFIELD[arr.dtype[n].str[1:]])
              for n in arr.dtype.names]
    return CloudBody(fields, arr.dtype.itemsize, len(gmap), arr.tobytes())


def decode_cloud(fields: List[CloudField], point_step: int, width: int, height: int,
                 data, is_bigendian: bool = False) -> GaussianMap:
    """PointCloud2 body -> GaussianMap; raises ValueError on a malformed cloud."""
    n = int(width) * int(height)
    end = '>' if is_bigendian else '<'
    names, formats, offsets = [], [], []
    for f in fields:
        if f.datatype not in POINTFIELD_DTYPES:
            raise ValueError(f'PointCloud2 field {f.name!r} has unknown datatype {f.datatype}')
        if f.count != 1:
            raise ValueError(f'PointCloud2 field {f.name!r} has count {f.count}; expected 1')
        names.append(f.name)
        formats.append(end + POINTFIELD_DTYPES[f.datatype])
        offsets.append(f.offset)
    if n == 0:
        buf = b''
    else:
        buf = memoryview(data).cast('B') if not isinstance(data, (bytes, bytearray)) else data
        if len(buf) < n * point_step:
            raise ValueError(f'PointCloud2 data has {len(buf)} bytes, expected '
                             f'{n * point_step} ({n} points x {point_step})')
    try:
        dtype = np.dtype({'names': names, 'formats': formats, 'offsets': offsets,
                          'itemsize': point_step})
    except ValueError as e:
        raise ValueError(f'PointCloud2 field layout is invalid: {e}') from None
    arr = np.frombuffer(buf, dtype=dtype, count=n) if n else np.zeros(0, dtype=dtype)
    missing = [k for k in REQUIRED_FIELDS if k not in names]
    if missing:
        raise ValueError(f'PointCloud2 is not a Gaussian map: missing fields {missing}')
    return _map_from_columns({k: arr[k] for k in names}, 'PointCloud2')
