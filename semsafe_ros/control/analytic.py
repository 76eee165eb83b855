"""Closed-form position barriers (spheres, walls, their soft-min) for testing the controller.

Each exposes ``evaluate(p) -> (h, grad (3,), hess (3,3))``, the same triple the
CBF-QP takes from the map's SafetyBarrier, so rows, the QP and closed-loop
invariance can be checked where the true h is known exactly.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np


@dataclass
class Sphere:
    """h = |p - c| - r (signed distance to a ball)."""

    center: Sequence[float]
    radius: float

    def evaluate(self, p):
        c = np.asarray(self.center, float)
        d = np.asarray(p, float) - c
        m = max(float(np.linalg.norm(d)), 1e-9)
        n = d / m
        return m - self.radius, n, (np.eye(3) - np.outer(n, n)) / m


@dataclass
class Wall:
    """h = n . (p - p0) for a unit normal n pointing into the safe side."""

    point: Sequence[float]
    normal: Sequence[float]

    def evaluate(self, p):
        n = np.asarray(self.normal, float)
        n = n / np.linalg.norm(n)
        return float(n @ (np.asarray(p, float) - np.asarray(self.point, float))), n, np.zeros((3, 3))


@dataclass
class SoftMin:
    """h = -(1/beta) log sum exp(-beta h_i), with exact gradient and Hessian (like eq. 5-9)."""

    parts: Sequence
    beta: float = 20.0

    def evaluate(self, p):
        vals = [b.evaluate(p) for b in self.parts]
        h = np.array([v[0] for v in vals])
        G = np.array([v[1] for v in vals])
        Hs = np.array([v[2] for v in vals])
        hmin = h.min()
        w = np.exp(-self.beta * (h - hmin))
        s = w.sum()
        w /= s
        val = hmin - np.log(s) / self.beta
        g = w @ G
        hess = np.einsum('i,ijk->jk', w, Hs) - self.beta * (np.einsum('i,ij,ik->jk', w, G, G) - np.outer(g, g))
        return float(val), g, hess

    def min_part(self, p) -> float:
        return float(min(b.evaluate(p)[0] for b in self.parts))
