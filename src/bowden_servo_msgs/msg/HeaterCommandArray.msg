# The PWM heater duties of several servos in one message: what a controller serving several
# joints (its `joints` parameter) sends to the simulator or the hardware interfaces of those
# joints, on servo/heater_command. Each receiver takes the entries of the joints it drives and
# ignores the others; each entry follows HeaterCommand's rules (duty in [0, 1], 0 = heater off,
# a value not finite or out of range is refused and applies 0).

# stamp: when the duties were computed (the feedback they answer is in source_stamp).
std_msgs/Header header

# The joints, and the duty of each, in [0, 1]; the two arrays are equally long.
string[] joint_names
float64[] duty

# Stamp of the joint_states message the duties were computed from; zero if none.
builtin_interfaces/Time source_stamp
