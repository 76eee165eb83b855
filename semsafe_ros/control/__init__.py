"""Control core: dynamics, CBF rows, the CBF-QP (piqp), nominal controllers, A* planning.

Plain numpy/scipy/piqp; no rclpy or message imports (the ROS node adapts these).
"""
