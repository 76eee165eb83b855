"""ROS 2 adapters: the only package that imports rclpy or message types."""
