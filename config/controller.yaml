# Parameters of the `controller` node: position control of one servo.
#   ros2 run bowden_servo_ros controller --ros-args --params-file config/controller.yaml
# Gains of 0 (or dead zones < 0) mean "from the LPV design": `lpv_table` prints the values
# and why. Units SI, angles in rad.
/**/controller:  # any namespace: /controller, /left/controller, ...
  ros__parameters:
    joint_name: servo_joint          # the entry of joint_command and joint_states to use
    joints: []                       # several servos in one node: [thumb, index, ...], each
                                     # its own law; per-joint values as thumb: {limits: ...}
                                     # (README, "Many servos"); empty = joint_name alone
    algorithm: smc                   # smc: second-order sliding mode (the paper's); pid
    control_rate: 200.0              # Hz, rate of joint_states the design assumes
    duty_max: 1.0                    # ceiling of the duty the law asks for (the hardware
                                     # and the firmware cap it again)
    limits:                          # inside the model's reachable stroke, -48.3..43.9 deg
      position_min: -0.7853981633974483  # rad, -45 deg: the paper's swing, 3.3 deg above rest
      position_max: 0.6981317007977318   # rad, +40 deg: 3.9 deg short of the stroke's end
    stall_timeout: 10.0              # s of full duty without progress -> duty 0 (stalled)
    stall_progress: 0.008726646259971648  # rad (0.5 deg): what counts as progress
    command_timeout: 1.0             # s without a joint_command -> command_timeout_action
    command_timeout_action: relax    # relax: heater off; hold: keep the last reference
    feedback_timeout: 0.1            # s without joint_states -> heater off
    start_enabled: true              # else duty 0 until ~/enable (std_srvs/SetBool) true
    gains:
      rate_loop_gain: 1.0            # Gamma on the LPV peak-gain snapshot, (0, 4]
      sliding_bandwidth: 0.0         # 1/s, alpha near the target; 0 -> LPV design (32.9)
      reaching_bandwidth: 0.0        # 1/s, slope beyond the knee; 0 -> LPV design (132)
      fast_root: 0.0                 # 1/s, gamma; 0 -> LPV design (100)
      observer_bandwidth: 0.0        # rad/s; 0 -> a quarter of the slowest mechanical pole
      dead_zone: -1.0                # rad; < 0 -> one ADC count or 3 noise sd
      reversal_dead_zone: -1.0       # rad; < 0 -> 3 ADC counts
      reference_feedforward: true    # use the reference rate in e'
      heating_lag: 0.1               # s of heating lag the design model lacks, budgeted in
                                     # the stop delay (SMC): the truth plant's wire runs ahead
                                     # of its tube; 0 = none
      hold_band: -1.0                # rad; a still reference held within it at rest
                                     # freezes the heater power (no hunting through the
                                     # gap); < 0 -> 1.5 ADC counts, 0 = off
      pid_kp: 0.0                    # W/rad; 0 -> SIMC design (pid only)
      pid_ti: 0.0                    # s; 0 -> SIMC design
      pid_td: 0.0                    # s; 0 -> SIMC design
    assumed_latency: 0.005           # s of transport in the loop until servo/state reports
                                     # its command_latency (the surface is scheduled on it)
    max_update_gap: 0.5              # s: a longer gap restarts the law bumplessly
    min_supply_voltage: 1.0          # V: below it the heater cannot work, duty 0
    diagnostics_period: 1.0          # s
    model_file: ''                   # identify's fitted file: its model.* replace these
                                     # (per joint: thumb: {model_file: thumb.yaml})
    model:                           # the device the LPV design assumes, lumped: by default
                                     # the design model of the simulator's truth plant
                                     # (core.model.truth.design_parameters), or your
                                     # calibrated device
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
