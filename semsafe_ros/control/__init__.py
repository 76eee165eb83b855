"""Control core: dynamics, CBF rows, the CBF-QP (piqp), nominal controllers, A* planning.

Plain numpy/scipy/piqp; no rclpy or message imports (the ROS node adapts these).
See docs/control.md.
"""
from .actuation import DriveCommand, TwistCommand, ackermann_drive, twist
from .cbf_qp import CbfQpController, QpParams, QpResult
from .dynamics import Ackermann, DoubleIntegrator, Dynamics, Unicycle, make_dynamics
from .nominal import PDGoal, PurePursuit
from .planner import AStarPlanner, GridParams, OccupancyGrid, PlanResult, ReplanningPlanner
from .rows import (RowGains, braking_barrier, braking_row, perception_row, safety_row,
                   stopping_distance)

__all__ = ['DriveCommand', 'TwistCommand', 'ackermann_drive', 'twist', 'CbfQpController', 'QpParams',
           'QpResult', 'Ackermann', 'DoubleIntegrator', 'Dynamics', 'Unicycle', 'make_dynamics',
           'PDGoal', 'PurePursuit', 'AStarPlanner', 'GridParams', 'OccupancyGrid', 'PlanResult',
           'ReplanningPlanner', 'RowGains', 'perception_row', 'safety_row', 'braking_barrier',
           'braking_row', 'stopping_distance']
