# Ground truth of several simulated plants in one message, from a simulator serving several
# joints (its `joints` parameter), on simulator/truth. One entry per joint, in the order of
# the simulator's joints.

std_msgs/Header header

PlantTruth[] joints
