"""semsafe_ros: semantic, risk-aware safe navigation in 3D Gaussian Splatting maps."""
import os as _os

# OpenMP worker threads (torch's and numba's share one libgomp) wait passively between
# parallel regions unless the user chose otherwise. libgomp reads this once, when torch
# loads it, so it is set here, before anything imports torch. With the default (spinning)
# a 2-thread perception evaluation took 2-3x as long as a 1-thread one while another
# process held the second core (docs/perception.md, "Threads under load").
_os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
