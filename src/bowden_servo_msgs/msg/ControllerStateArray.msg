# The internal state of the position controllers of several joints in one message, from a
# controller serving several joints (its `joints` parameter), on controller/state. One entry
# per joint that was controlled at this step, in the order of the controller's joints.

std_msgs/Header header

ControllerState[] joints

# Velocity of each entry's reference, rad/s: the desired velocity of the trajectory in
# progress (joint_trajectory), 0 for a set-point. As long as joints; entry i is joints[i]'s.
float64[] reference_velocity
