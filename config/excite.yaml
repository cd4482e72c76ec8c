# Parameters of the `excite` node: the identification experiment (README, "Your own device").
#   ros2 run bowden_servo_ros excite --ros-args --params-file config/excite.yaml -p output:=run1
# It heats open loop with a program of rest, steps, reversals and a pseudo-random segment,
# records joint_states, servo/state, servo/heater_command (and simulator/truth) to `output`,
# and ends by itself with the heater off. Units SI, angles in rad.
/**/excite:  # any namespace
  ros__parameters:
    joint_name: servo_joint          # the entry of joint_states to use
    duration: 300.0                  # s, the whole program (>= 60)
    seed: 1                          # of the pseudo-random segment's hold times
    duty_max: 1.0                    # ceiling of the duty it sends
    output: ''                       # bag directory; '' -> excite_YYYY_MM_DD-HH_MM_SS
    limits:
      position_min: -0.7853981633974483  # rad, bottom of the window (the rest, -45 deg)
      position_max: 0.6981317007977318   # rad, +40 deg: heater off within the margin of it
    position_margin: 0.05235987755982989  # rad (3 deg): back-off band under position_max
    temperature_limit: 110.0         # degC: the model's steady wire temperature at the
                                     # highest power the program may use
    feedback_timeout: 0.5            # s without joint_states -> stop, heater off
    min_supply_voltage: 1.0          # V: a lower supply stops it
    model:                           # the device the program is scaled to (as the
                                     # controller's model.*): its hold powers, time constant
                                     # and conductance (the power cap)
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
