# The low-level state of several servos in one message, from a simulator or hardware
# interface serving several joints (its `joints` parameter), on servo/state at the feedback
# rate. One entry per joint, in the order of the node's joints; each entry's header stamp is
# when its potentiometer was sampled.

std_msgs/Header header

ServoState[] servos
