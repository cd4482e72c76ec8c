# The internal state of the position controller of one servo, published at the
# control rate, for tuning and analysis (the paper's Fig. 12 is drawn from it).

# MODE of the controller.
uint8 MODE_DISABLED = 0   # disabled through ~/enable; duty 0
uint8 MODE_IDLE = 1       # enabled, no valid joint_command yet; duty 0
uint8 MODE_TRACKING = 2   # tracking the last joint_command
uint8 MODE_HOLDING = 3    # command timed out, holding the last reference
uint8 MODE_RELAXED = 4    # command timed out, heater off
uint8 MODE_FAULT = 5      # no fresh feedback; heater off

std_msgs/Header header

string joint_name

# The control law in use: 'smc' or 'pid'.
string algorithm

uint8 mode

# Reference angle after the position limits, rad.
float64 reference

# Measured joint angle, rad.
float64 position

# Tracking error e = reference - position, rad, and its estimated first and
# second time derivatives, rad/s and rad/s^2.
float64 error
float64 error_rate
float64 error_acceleration

# Sliding variable s = e'' + 2 alpha e' + alpha^2 e, rad/s^2 (0 for 'pid').
float64 sliding_variable

# Heater duty sent, in [0, 1].
float64 duty

# True while the law asked for more than the duty range allows.
bool saturated
