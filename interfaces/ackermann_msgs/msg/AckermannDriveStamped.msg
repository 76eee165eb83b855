# Time-stamped Ackermann drive command.
std_msgs/Header header
AckermannDrive drive
