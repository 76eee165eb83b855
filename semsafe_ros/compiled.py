"""Optional compiled (numba) kernel modules.

The kernels live in their own modules (``safety/kernels.py``,
``render/information_kernels.py``, ``mapping/fusion_kernels.py``), which import numba at
the top; the code that uses
them imports them through :func:`optional_kernels` and keeps a numpy or torch path for
machines without numba.
"""
from __future__ import annotations

import importlib


def optional_kernels(module: str, what: str, required: bool = False):
    """The kernel module ``module``, or None where it (numba) does not import; an
    ImportError naming ``what`` instead when ``required``."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        if required:
            raise ImportError(f'{what}: numba does not import ({e})') from e
        return None
