# The estimator's belief about the hidden state of one servo (the `estimator` node, at the
# feedback rate): what the simulator's PlantTruth holds, estimated from the measured angle,
# the applied duty and the supply (core.model.estimator).

# BRANCH of the phase kinetics the estimate is on (the paper's eq. 3), as PlantTruth's.
int8 BRANCH_COOLING = -1  # austenite -> martensite curve
int8 BRANCH_HEATING = 1   # martensite -> austenite curve

# stamp: that of the joint_states sample the estimate is for.
std_msgs/Header header

string joint_name

# The wire's temperature, degC, and the variance of its estimate, K^2.
float64 wire_temperature
float64 wire_temperature_variance

# The PTFE tube's temperature, degC, and its variance, K^2; NaN for the bare wire (one node).
float64 tube_temperature
float64 tube_temperature_variance

# Martensite phase fraction xi, in [0, 1] (1 = cold and long), and its variance.
float64 martensite_fraction
float64 martensite_fraction_variance

int8 branch

# dxi/dT on the active branch at the estimate, 1/K (<= 0; 0 inside the hysteresis gap).
float64 branch_slope

# Joule heating power over the last sample period, W (the model's, from duty, supply, xi).
float64 heating_power
