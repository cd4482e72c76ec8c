# The PWM heater duty for one Bowden-tube SMA servo, from the controller to the
# hardware interface or the simulator.
#
# The duty is the fraction of each PWM period the MOSFET conducts, so the mean
# heating power is duty * V_supply^2 / R_wire. Heater off (duty 0) is the safe
# state: the receiver turns the heater off when commands stop arriving within
# its timeout, and clamps the duty to its own maximum.

# stamp: when the duty was computed (the feedback it answers is in source_stamp).
std_msgs/Header header

# Duty in [0, 1]; 0 = heater off. Values outside [0, 1] or not finite are
# refused by the receiver, which then applies 0.
float64 duty

# Stamp of the joint_states message the duty was computed from; zero if none.
# The receiver uses it to measure the control loop's latency.
builtin_interfaces/Time source_stamp
