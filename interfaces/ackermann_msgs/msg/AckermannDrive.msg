# Driving command for a car-like vehicle using Ackermann steering.
# Desired virtual angle of the front wheels (radians, positive left).
float32 steering_angle
# Desired rate of change of the steering angle (radians/second); 0 means as fast as possible.
float32 steering_angle_velocity
# Desired forward speed (m/s; negative is reverse).
float32 speed
# Desired acceleration (m/s^2); 0 means as fast as possible.
float32 acceleration
# Desired jerk (m/s^3); 0 means as fast as possible.
float32 jerk
