"""Closed-loop simulation of nominal controller -> CBF-QP filter -> dynamics on a known barrier.

Used by ``semsafe simulate``, the forward-invariance tests and the control
benchmark. The barrier is any callable ``p -> BarrierValue | (h, grad, hess)``
(the map's SafetyBarrier or an analytic one); the nominal controller is any
callable ``x -> u_ref``. No perception barrier here (the map is known).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, List, Optional

import numpy as np

from .cbf_qp import CbfQpController, QpResult, unpack_safety
from .dynamics import Ackermann, DoubleIntegrator, Dynamics
from .nominal import PDGoal, PurePursuit
from .planner import ReplanningPlanner


@dataclass
class LoopLog:
    dt: float
    states: np.ndarray            # (T+1, n)
    positions: np.ndarray         # (T+1, 3)
    u: np.ndarray                 # (T, m)
    u_ref: np.ndarray             # (T, m)
    h_s: np.ndarray               # (T+1,) certified lower bound of h_s at each state
    delta: np.ndarray             # (T,)
    status: List[str]
    ok: np.ndarray                # (T,) bool
    solve_ms: np.ndarray          # (T,) piqp time (0 where the solver did not run)
    step_ms: np.ndarray           # (T,) rows + solve + check
    barrier_ms: np.ndarray        # (T,) barrier evaluation
    goal: np.ndarray
    reached: bool = False
    extras: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.u)

    def metrics(self, planar: bool) -> dict:
        """The contract keys of ``semsafe simulate --json`` except min_rho (needs the map)."""
        k = 2 if planar else 3
        d = np.linalg.norm(self.positions[:, :k] - self.goal[:k], axis=1)
        d0 = float(d[0])
        solved = self.ok & (self.solve_ms > 0)
        return {
            'min_h_s': float(np.min(self.h_s)),
            'goal_progress': float(1.0 - d.min() / d0) if d0 > 0 else 1.0,
            'control_deviation': float(np.mean(np.linalg.norm(self.u - self.u_ref, axis=1))) if self.steps else 0.0,
            'qp_failures': int(np.sum(~self.ok)),
            'solve_ms_median': float(np.median(self.solve_ms[solved])) if solved.any() else float('nan'),
            'steps': int(self.steps),
            'qp_step_ms_median': float(np.median(self.step_ms)) if self.steps else float('nan'),
            'qp_step_ms_p99': float(np.percentile(self.step_ms, 99)) if self.steps else float('nan'),
            'barrier_ms_median': float(np.median(self.barrier_ms)) if self.steps else float('nan'),
            'final_distance': float(d[-1]),
            'reached_goal': bool(self.reached),
            'fallback_statuses': sorted(set(s for s, o in zip(self.status, self.ok) if not o)),
        }


def run_closed_loop(dyn: Dynamics, controller: CbfQpController, barrier: Callable, nominal: Callable,
                    x0, goal, steps: int, dt: float, goal_tolerance: float = 0.05,
                    stop_at_goal: bool = True) -> LoopLog:
    """Simulate ``steps`` periods of length dt (zero-order hold) from x0."""
    if steps < 0 or not dt > 0:
        raise ValueError(f'need steps >= 0 and dt > 0, got {steps}, {dt}')
    x = np.asarray(x0, dtype=float).copy()
    goal = np.asarray(goal, dtype=float)
    planar = not isinstance(dyn, DoubleIntegrator)
    k = 2 if planar else 3
    X, P, U, UR, H, D, S, OK, SM, STM, BM = [x.copy()], [dyn.position(x)], [], [], [], [], [], [], [], [], []
    reached = False
    for _ in range(steps):
        p = dyn.position(x)
        tb = time.perf_counter()
        sv = barrier(p)
        BM.append((time.perf_counter() - tb) * 1e3)
        h = unpack_safety(sv)[0]
        H.append(h)
        u_ref = np.asarray(nominal(x), dtype=float)
        r: QpResult = controller.step(x, u_ref, sv)
        U.append(r.u)
        UR.append(u_ref)
        D.append(r.delta)
        S.append(r.status)
        OK.append(r.ok)
        SM.append(r.solve_ms)
        STM.append(r.step_ms)
        x = dyn.step(x, r.u, dt)
        X.append(x.copy())
        P.append(dyn.position(x))
        if np.linalg.norm(P[-1][:k] - goal[:k]) < goal_tolerance:
            reached = True
            if stop_at_goal and _at_rest(dyn, x):
                break
    H.append(unpack_safety(barrier(P[-1]))[0])
    m = dyn.m
    return LoopLog(dt=dt, states=np.array(X), positions=np.array(P),
                   u=np.array(U).reshape(-1, m), u_ref=np.array(UR).reshape(-1, m), h_s=np.array(H),
                   delta=np.array(D), status=S, ok=np.array(OK, bool), solve_ms=np.array(SM),
                   step_ms=np.array(STM), barrier_ms=np.array(BM), goal=goal, reached=reached)


def _at_rest(dyn, x) -> bool:
    if isinstance(dyn, DoubleIntegrator):
        return float(np.linalg.norm(x[3:6])) < 1e-2
    if isinstance(dyn, Ackermann):
        return abs(float(x[3])) < 1e-2
    return True


class GoalNominal:
    """The nominal controller of ``semsafe simulate``: PD to the goal for the double
    integrator, A* (replanned when needed) + pure pursuit for the ground models."""

    def __init__(self, dyn: Dynamics, goal, planner: Optional[ReplanningPlanner] = None,
                 pd: Optional[PDGoal] = None, pursuit: Optional[PurePursuit] = None):
        self.dyn = dyn
        self.goal = np.asarray(goal, float)
        self.planner = planner
        self.pd = pd or PDGoal()
        self.pursuit = pursuit or PurePursuit()
        self.path = None
        self.no_path_steps = 0
        if not isinstance(dyn, DoubleIntegrator) and planner is None:
            raise ValueError('ground models need a planner for their nominal path')

    def __call__(self, x):
        if isinstance(self.dyn, DoubleIntegrator):
            return self.pd(self.dyn, x, self.goal)
        path = self.planner.update(x[:2], self.goal[:2])
        if path is not self.path:
            self.pursuit.reset()
            self.path = path
        if path is None:       # no path: the nominal asks to stop (the filter still runs)
            self.no_path_steps += 1
            if isinstance(self.dyn, Ackermann):
                return np.array([-math.copysign(min(self.dyn.a_brake, abs(x[3]) / 0.05), x[3]), 0.0])
            return np.zeros(self.dyn.m)
        return self.pursuit(self.dyn, x, path)
