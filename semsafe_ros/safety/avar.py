"""Per-Gaussian AV@R clearance (paper eq. 1-3, DESIGN.md section 2).

The uncertain distance from the robot position p to Gaussian i is modelled as
``d_i ~ N(m, s^2)`` with ``m = |p - mu_i|`` and ``s^2 = n^T Sigma_i n``
(``n = (p - mu_i) / m``, ``Sigma_i = Sigma_geo + Sigma_pos``). For a normal
distribution the lower-tail average value at risk has the closed form
``AV@R_eps(d) = m - c_eps s`` with ``c_eps = phi(Phi^-1(eps)) / eps``.

Everything here is vectorised over Gaussians and written on the 6 unique
entries of the symmetric covariance (order ``xx, yy, zz, xy, xz, yz``), the
layout the barrier's index stores, so no (N, 3, 3) temporaries are built in
the hot path.
"""
from __future__ import annotations

import math

import numpy as np

# Floors that keep n = r/m and grad s = (...)/(s m) finite. M_FLOOR is in scene
# units (a robot exactly on a mean gets an arbitrary but fixed direction);
# S2_FLOOR is a variance below which the spread is treated as constant.
M_FLOOR = 1e-9
S2_FLOOR = 1e-24

# Order of the 6 unique covariance entries used throughout safety/.
SYM6 = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
SYM6_ROWS = np.array([a for a, _ in SYM6])   # row and column of each entry, for fancy indexing
SYM6_COLS = np.array([b for _, b in SYM6])


def c_epsilon(epsilon: float) -> float:
    """``phi(Phi^-1(eps)) / eps``: the AV@R multiplier of the standard deviation.

    eps = 0.1 (c = 0.90) gives 1.7550, eps = 0.25 (c = 0.75) gives 1.2711.
    """
    eps = float(epsilon)
    if not (0.0 < eps < 1.0) or math.isnan(eps):
        raise ValueError(f'epsilon must lie in (0, 1), got {epsilon}')
    from scipy.special import ndtri  # inverse standard normal CDF
    z = float(ndtri(eps))
    return math.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi) / eps


def sym6(cov: np.ndarray) -> np.ndarray:
    """(N, 3, 3) symmetric -> (N, 6) unique entries in SYM6 order."""
    cov = np.asarray(cov, dtype=np.float64).reshape(-1, 3, 3)
    return np.stack([cov[:, a, b] for a, b in SYM6], axis=1)


def sym6_to_matrices(s6: np.ndarray) -> np.ndarray:
    """(N, 6) in SYM6 order -> (N, 3, 3)."""
    s6 = np.asarray(s6, dtype=np.float64).reshape(-1, 6)
    out = np.empty((s6.shape[0], 3, 3))
    out[:, SYM6_ROWS, SYM6_COLS] = s6
    out[:, SYM6_COLS, SYM6_ROWS] = s6
    return out


def max_std(s6: np.ndarray) -> np.ndarray:
    """sqrt of the largest eigenvalue of each covariance: the bound ``s <= max_std``.

    Uses the eigenvalues of the full matrices; a tiny relative pad keeps the
    bound conservative under rounding.
    """
    if len(s6) == 0:
        return np.zeros(0)
    lam = np.linalg.eigvalsh(sym6_to_matrices(s6))[:, -1]
    return np.sqrt(np.maximum(lam, 0.0)) * (1.0 + 1e-9) + 1e-300


def avar_distance(P: np.ndarray, means: np.ndarray, s6: np.ndarray, c_eps: float):
    """AV@R_eps of the distance from each row of P to the matching Gaussian.

    P and means are (J, 3) (broadcastable), s6 is (J, 6). Returns
    ``(avar, m, s)``, each (J,). A reference implementation; the barrier uses
    its own fused kernel that also returns derivatives.
    """
    r = np.asarray(P, dtype=np.float64) - means
    m = np.maximum(np.sqrt(np.einsum('ij,ij->i', r, r)), M_FLOOR)
    n = r / m[:, None]
    q = (n[:, 0] ** 2 * s6[:, 0] + n[:, 1] ** 2 * s6[:, 1] + n[:, 2] ** 2 * s6[:, 2]
         + 2.0 * (n[:, 0] * n[:, 1] * s6[:, 3] + n[:, 0] * n[:, 2] * s6[:, 4]
                  + n[:, 1] * n[:, 2] * s6[:, 5]))
    s = np.sqrt(np.maximum(q, S2_FLOOR))
    return m - c_eps * s, m, s


def clearance_terms(r: np.ndarray, s6: np.ndarray, kappa, c_eps: float,
                    robot_radius: float, order: int = 2):
    """Semantic clearance ``rho = kappa (m - c_eps s - r_rob)`` and its derivatives.

    Column layout (one column per (query, Gaussian) pair, for fast numpy):
    ``r`` (3, J) is ``p - mu``, ``s6`` (6, J) the total covariance in SYM6
    order, ``kappa`` (J,) or a scalar. Returns ``rho`` (J,), and for
    ``order >= 1`` the gradient (3, J) w.r.t. p, for ``order >= 2`` the Hessian
    as (6, J) in SYM6 order.

    Derivation (with ``t = r.r``, ``u = Sigma r``, ``f = s^2 = r.u / t``,
    ``a = u - f r``): ``grad m = r/m``, ``grad s = a / (t s)``,
    ``hess m = (I - n n^T)/m``,
    ``hess s = (Sigma - f I - 2 (r a^T + a r^T)/t) / (t s) - a a^T / (t^2 s^3)``.
    A robot closer than M_FLOOR to a mean is moved to ``mu + M_FLOOR e_x``;
    a spread below sqrt(S2_FLOOR) is held constant (zero derivatives).
    """
    r0, r1, r2 = r[0], r[1], r[2]
    t = r0 * r0
    t += r1 * r1
    t += r2 * r2
    close = t < M_FLOOR * M_FLOOR
    if close.any():
        r = np.array(r, dtype=np.float64)
        r[:, close] = np.array([[M_FLOOR], [0.0], [0.0]])
        r0, r1, r2 = r[0], r[1], r[2]
        t[close] = M_FLOOR * M_FLOOR
    S00, S11, S22, S01, S02, S12 = s6[0], s6[1], s6[2], s6[3], s6[4], s6[5]
    if order < 1:  # value only: the leanest expression (the exact path runs it on every Gaussian)
        q = S00 * r0 * r0 + S11 * r1 * r1 + S22 * r2 * r2 + 2.0 * (
            S01 * r0 * r1 + S02 * r0 * r2 + S12 * r1 * r2)
        q /= t
        np.maximum(q, S2_FLOOR, out=q)
        s = np.sqrt(q, out=q)
        m = np.sqrt(t, out=t)
        s *= -c_eps
        s += m
        s -= robot_radius
        if not np.isscalar(kappa) or kappa != 1.0:
            s *= kappa
        return s
    u0 = S00 * r0 + S01 * r1 + S02 * r2
    u1 = S01 * r0 + S11 * r1 + S12 * r2
    u2 = S02 * r0 + S12 * r1 + S22 * r2
    inv_t = 1.0 / t
    f = (r0 * u0 + r1 * u1 + r2 * u2) * inv_t
    flat = f < S2_FLOOR
    s = np.sqrt(np.maximum(f, S2_FLOOR))
    m = np.sqrt(t)
    rho = kappa * (m - c_eps * s - robot_radius)
    inv_m = 1.0 / m
    inv_ts = inv_t / s
    if flat.any():
        inv_ts = np.where(flat, 0.0, inv_ts)
    a0, a1, a2 = u0 - f * r0, u1 - f * r1, u2 - f * r2
    cg = c_eps * inv_ts
    grad = np.empty((3, len(t)))
    grad[0] = kappa * (r0 * inv_m - cg * a0)
    grad[1] = kappa * (r1 * inv_m - cg * a1)
    grad[2] = kappa * (r2 * inv_m - cg * a2)
    if order < 2:
        return rho, grad
    # hess rho / kappa = hess m - c hess s, assembled per unique entry.
    inv_m3 = inv_m * inv_m * inv_m
    two_t = 2.0 * inv_t
    aa = inv_ts * inv_t / (s * s)            # 1 / (t^2 s^3), zero when flat
    hess = np.empty((6, len(t)))
    rr = (r0, r1, r2)
    av = (a0, a1, a2)
    for k, (i, j) in enumerate(SYM6):
        ri, rj, ai, aj = rr[i], rr[j], av[i], av[j]
        hm = -ri * rj * inv_m3
        hs = s6[k] - two_t * (ri * aj + ai * rj)
        if i == j:
            hm = hm + inv_m
            hs = hs - f
        hess[k] = kappa * (hm - c_eps * (hs * inv_ts - ai * aj * aa))
    return rho, grad, hess
