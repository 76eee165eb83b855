"""Safety core: AV@R clearance, the composite soft-min barrier and its certified-culling index."""
from .avar import c_epsilon, clearance_terms
from .barrier import BarrierParams, BarrierValue, SafetyBarrier

__all__ = ['c_epsilon', 'clearance_terms', 'BarrierParams', 'BarrierValue', 'SafetyBarrier']
