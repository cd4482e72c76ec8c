# The low-level state of one servo, from the hardware interface or the
# simulator, at the feedback rate.

# FAULT flags: a bit set means the condition holds now (or is latched).
# The low six bits are set by the microcontroller (see firmware/PROTOCOL.md);
# the simulator reproduces them. The high bits are set on the host.
uint32 FAULT_NONE = 0
uint32 FAULT_WATCHDOG_TRIPPED = 1       # no valid heater command within the watchdog timeout; latched
uint32 FAULT_DUTY_CAPPED = 2            # the commanded duty was above the cap and was clipped
uint32 FAULT_THERMAL_BUDGET_SPENT = 4   # duty-time integral over its budget; heater cut
uint32 FAULT_POTENTIOMETER_OPEN = 8     # potentiometer reads at the bottom rail (wiper open, pulled down); heater cut
uint32 FAULT_POTENTIOMETER_SHORTED = 16  # potentiometer reads at the top rail; heater cut
uint32 FAULT_RESET = 32                 # the microcontroller was reset (brown-out, watchdog)
uint32 FAULT_OVER_TEMPERATURE = 64      # wire temperature over its limit; heater cut (simulator)
uint32 FAULT_LINK_LOST = 128            # no feedback from the microcontroller (host side)

# stamp: when the potentiometer was sampled (host clock, or sim time).
std_msgs/Header header

# The joint this servo drives (the joint_name parameter).
string joint_name

# Raw potentiometer reading in ADC counts, 0 .. potentiometer_full_scale.
uint32 potentiometer_counts
uint32 potentiometer_full_scale

# Calibrated joint angle, rad (REP 103: counter-clockwise positive).
float64 position

# Duty the heater runs at now, in [0, 1], after the safety clamps.
float64 duty_applied

# Last duty commanded on servo/heater_command, in [0, 1].
float64 duty_commanded

# Measured supply voltage across wire and MOSFET, V.
float64 supply_voltage

# True while heating is allowed (hardware interface active, not faulted).
bool heater_enabled

# Bitwise OR of the FAULT_* constants above.
uint32 fault_flags

# Loop latency of the heater command in effect, s: from the measurement it was computed from
# (its source_stamp) to the moment it reached the heater, as this servo measured it. NaN if
# unknown (no heater command yet, or one without a source_stamp). The controller schedules
# its sliding surface on it.
float64 command_latency
