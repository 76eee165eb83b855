"""Closed-loop simulator: procedural scenes, raycast RGB-D sensors, ground-truth collisions,
and the world that integrates commands through the control core's dynamics."""
