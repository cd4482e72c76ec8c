# Parameters of the `estimator` node: the hidden state of one servo (wire and tube
# temperature, martensite fraction) from joint_states and servo/state, on servo/estimate.
#   ros2 run bowden_servo_ros estimator --ros-args --params-file config/estimator.yaml
# The filter: core.model.estimator (an EKF on the design model split in two thermal nodes).
# Units SI, temperatures in degC, angles in rad.
/**/estimator:  # any namespace: /estimator, /left/estimator, ...
  ros__parameters:
    joint_name: servo_joint          # the entry of joint_states to use
    filter:
      wire_tube_conductance: 0.3     # W/K, G_wt of the split: the truth plant's CALIBRATED
                                     # value (physical range 0.028-0.43 W/K); 0 = one node
      power_error: 0.05              # relative 1-sigma error of the heating power
      loss_error: 0.05               # relative 1-sigma error of the loss to ambient
      ambient_std: 1.0               # K, 1-sigma error of the ambient temperature
      kinetics_error: 0.3            # relative 1-sigma error of the predicted xi increment
      xi_rate_std: 0.01              # 1/sqrt(s), xi random walk
      mechanics_std: 0.0017453292519943296  # rad (0.1 deg): what the static map angle(xi)
                                     # leaves out (friction dead band, damping lag)
      hysteresis_std: 3.0            # K, error of T read off the branch (CALIBRATED: NEES
                                     # against the truth plant, bench_estimator.py)
      hysteresis_correlation: 0.5    # s, that error's correlation time
      min_branch_slope: 0.01         # 1/K: the branch tells T where |dxi/dT| >= it
      reversal_band: 2.0             # K: smaller reversals of the wire temperature are
                                     # closed minor loops (no re-anchoring of the branch)
      heat_bias_std: 2.0             # W, prior 1-sigma of the heat-balance bias (ambient
                                     # +-15 K or h +-50 % at 30 K over ambient)
      heat_bias_rate: 0.05           # W/sqrt(s), its drift
      initial_temperature_std: 10.0  # K, prior spread at a start (from ambient)
      max_gap: 1.0                   # s: a longer gap between joint_states restarts it
    diagnostics_period: 1.0          # s
    model:                           # the device the filter's model is built from, lumped:
                                     # the controller's model.* (by default the design model
                                     # of the simulator's truth plant), split in two nodes
      # NiTi wire [paper] 0.25 mm x 200 mm, Flexinol-type [datasheet]
      wire_diameter: 0.00025         # m
      wire_length: 0.2               # m
      wire_density: 6450.0           # kg/m^3 [datasheet]
      wire_specific_heat: 837.0      # J/(kg K) [datasheet]
      latent_heat: 24200.0           # J/kg, 24.2 J/g [datasheet]; 12-21 J/g in [lit]
      resistivity_martensite: 8.0e-07  # ohm m, 80 uohm cm [datasheet] -> 3.26 ohm
      resistivity_austenite: 1.0e-06   # ohm m, 100 uohm cm [datasheet] -> 4.07 ohm
      youngs_modulus_martensite: 28.0e+09  # Pa, low end of 28-40 GPa [lit]
      youngs_modulus_austenite: 75.0e+09   # Pa, low end of 75-83 GPa [lit]
      recoverable_strain: 0.04       # eps_L: 8 mm stroke over 200 mm [paper]
      # Logistic phase kinetics (eqs. 2-3): the truth plant's "70 C" alloy (As/Af/Ms/Mf =
      # 68/78/52/42 C [lit]) shifted to the wire's stress under the band (Clausius-Clapeyron)
      austenite_centre_temperature: 79.51898646904404   # C_A, degC
      martensite_centre_temperature: 53.51898646904404  # C_M, degC
      transformation_steepness: 0.589      # k = 2 ln(19) / (Af - As): 5%..95% over 10 K
      # PTFE Bowden tube [paper] 1/16 in OD, 1/32 in ID; PTFE [datasheet]
      has_tube: true                 # false: the bare wire in still air (Fig. 9 comparison)
      tube_outer_diameter: 0.0015875  # m
      tube_inner_diameter: 0.000794   # m
      tube_density: 2180.0           # kg/m^3, middle of 2130-2230
      tube_specific_heat: 1000.0     # J/(kg K)
      # W/(m^2 K) on the tube's outer surface: the truth plant's wire-tube gap and the
      # tube's 121 W/(m^2 K) [paper] in series, so that the hold power is the truth's
      heat_transfer_coefficient: 86.28637645821713
      bare_wire_heat_transfer_coefficient: 110.0  # W/(m^2 K), the truth plant's (calibrated)
      ambient_temperature: 22.0      # degC
      supply_voltage: 10.0           # V: the paper needed > 9 V to beat the bare wire
      # Mechanics at the wire's end (eq. 5); the paper gives no values
      effective_mass: 0.005          # kg: rocker and horn inertia over r^2 (r = 5.09 mm)
      damping: 20.0                  # N s/m: about critical with K_sma ~ 18 N/mm
      antagonist_preload: 2.0        # N: elastic band, about 40 MPa on the wire
      antagonist_stiffness: -20.0    # N/m: "slightly negative spring rate" [paper]
      load_torque: 0.0               # N m; rated torque is 0.049 N m [paper]
      angle_at_rest: -0.7853981633974483   # rad, -45 deg: the swing is centred [paper]
      stroke_angle: 1.5707963267948966     # rad, 90 deg for the 8 mm stroke [paper]
    potentiometer:
      resolution_bits: 12            # 10-bit ADC, oversampled 16x by the firmware
      electrical_travel: 5.934119456780721  # rad, 340 deg: "nearly 360 degree" [paper]
      counts_at_zero: 2048.0         # counts at joint angle 0 (mid-scale mounting)
      gain_error: 0.0                # relative error of counts per rad
      noise_counts: 0.5              # counts, standard deviation
      direction: 1                   # +1 or -1
