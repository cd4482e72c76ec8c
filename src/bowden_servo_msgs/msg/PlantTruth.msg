# Ground truth of the simulated plant, published by the simulator only, for
# analysis: what a real servo cannot measure.

# BRANCH of the phase kinetics (the paper's eq. 3).
int8 BRANCH_COOLING = -1  # austenite -> martensite curve
int8 BRANCH_HEATING = 1   # martensite -> austenite curve

std_msgs/Header header

string joint_name

# The wire's temperature, degC (as sensor_msgs/Temperature).
float64 wire_temperature

# The PTFE tube's temperature, degC; NaN for the bare wire in air.
float64 tube_temperature

# Tensile stress in the wire, Pa: it shifts the transformation temperatures.
float64 wire_stress

# Martensite phase fraction xi, in [0, 1]; 1 = cold and long.
float64 martensite_fraction

int8 branch

# True rocker angle, rad, and angular velocity, rad/s (before the potentiometer).
float64 position
float64 velocity

# Joule heating power, W, and wire resistance, ohm.
float64 heating_power
float64 wire_resistance

# External load torque, N m; positive opposes heating.
float64 load_torque
