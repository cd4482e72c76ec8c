# Parameters of the `simulator` node: the simulated Bowden-tube SMA servo, on the truth plant
# (two thermal nodes, return-point hysteresis, stress shift, Coulomb friction: README,
# "Calibration").
#   ros2 run bowden_servo_ros simulator --ros-args --params-file config/simulator.yaml
# Units are SI, angles in rad, temperatures in degC. Sources: [paper] = the source paper
# (Bowden tube NiTi actuators with LPV model and SMC), [datasheet] = Dynalloy Flexinol
# technical sheet or a PTFE property table, [lit] = published literature.
/**/simulator:  # any namespace: /simulator, /left/simulator, ...
  ros__parameters:
    joint_name: servo_joint          # shared by every node of one servo
    joints: []                       # several servos in one node: [thumb, index, ...], each
                                     # its own plant; <joint>: {plant: {...}, seed: 3, ...}
                                     # overrides plant.*, potentiometer.*, safety.*,
                                     # initial_temperature and seed for that joint
    feedback_rate: 200.0             # Hz, joint_states and servo/state (the MCU's rate)
    physics_rate: 1000.0             # Hz, plant integration step; a multiple of feedback_rate
    time_scale: 1.0                  # sim s per wall s; != 1 publishes /clock (use_sim_time)
    publish_clock: false             # also publish /clock at time_scale 1
    lockstep: false                  # step only when the controller has answered (sim time)
    lockstep_timeout: 0.5            # s of wall time without an answer: run free again
    publish_truth: true              # simulator/truth: temperature, phase fraction
    initial_temperature: .nan        # degC; NaN = ambient, fully martensite
    seed: 0                          # potentiometer noise seed (runs are repeatable)
    diagnostics_period: 1.0          # s
    safety:                          # the firmware's rules (firmware/PROTOCOL.md)
      command_timeout: 0.1           # s without a fresh heater command -> duty 0
      duty_max: 1.0                  # cap on the applied duty
      temperature_limit: 130.0       # degC, the wire: heater cut above it: 45 K above Af
                                     # of the 70 C alloy under the band (85 C), for fast
                                     # heating, and far below the ~400 C shape-setting
                                     # anneal that erases the training
      temperature_hysteresis: 10.0   # K of cooling before heating may resume
    plant:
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
      # Logistic phase kinetics (eqs. 2-3) with return-point memory, at reference_stress.
      # CALIBRATED (README, "Calibration"): the "70 C" alloy, As/Af/Ms/Mf = 68/78/52/42 C
      # [lit]; the "90 C" one moves the tube at 5 V only with wire_tube_conductance below
      # 0.22 W/K, and its Fig. 9 tube frequency is then 0.27 Hz against the paper's 0.1 Hz.
      austenite_centre_temperature: 73.0   # C_A = (As + Af) / 2, degC
      martensite_centre_temperature: 47.0  # C_M = (Ms + Mf) / 2, degC
      transformation_steepness: 0.589      # k = 2 ln(19) / (Af - As): 5%..95% over 10 K
      # PTFE Bowden tube [paper] 1/16 in OD, 1/32 in ID; PTFE [datasheet]
      has_tube: true                 # false: the bare wire in still air (Fig. 9 comparison)
      tube_outer_diameter: 0.0015875  # m
      tube_inner_diameter: 0.000794   # m
      tube_density: 2180.0           # kg/m^3, middle of 2130-2230
      tube_specific_heat: 1000.0     # J/(kg K)
      heat_transfer_coefficient: 121.0  # W/(m^2 K) on the tube's outer surface [paper]
      # CALIBRATED, bare wire only (the paper measured h only with the tube): Fig. 9's bare
      # wire, 0.08 Hz [paper]; 98 gives 0.067 Hz. Still-air cooling from 90 % to 10 % of
      # the stroke is then 4.5 s (Dynalloy: 5.5 s for the 70 C alloy [datasheet]).
      bare_wire_heat_transfer_coefficient: 110.0  # W/(m^2 K)
      ambient_temperature: 22.0      # degC
      supply_voltage: 10.0           # V: the paper needed > 9 V to beat the bare wire
      # Mechanics at the wire's end (eq. 5); the paper gives no values: stated estimates
      # (README, "Calibration"), none of which the thermal figures depend on
      effective_mass: 0.005          # kg: a ~2 g rocker of the 9.2 g servo [paper] at ~8 mm
                                     # radius of gyration, over the 5.1 mm arm
      damping: 20.0                  # N s/m: B / K_sma ~ 1 ms, far below the thermal poles
      antagonist_preload: 2.0        # N: elastic band, 41 MPa in the wire (below the 180 MPa
                                     # actuation stress [paper]); shifts C_A, C_M by +6.8 K
      antagonist_stiffness: -20.0    # N/m: "slightly negative spring rate" [paper]
      load_torque: 0.0               # N m; rated torque is 0.049 N m [paper]
      angle_at_rest: -0.7853981633974483   # rad, -45 deg: the swing is centred [paper]
      stroke_angle: 1.5707963267948966     # rad, 90 deg for the 8 mm stroke [paper]
      # The truth plant's own (README, "Calibration"): wire and tube are two thermal nodes
      wire_tube_conductance: 0.3     # W/K, CALIBRATED on Fig. 9's tube with motion at 5 V,
                                     # within 0.028 (concentric air gap) - 0.43 (PTFE wall)
      stress_coefficient: 6000000.0  # Pa/K, Clausius-Clapeyron, 6-13 MPa/K [lit]: low end
      reference_stress: 0.0          # Pa: the [lit] temperatures taken as load-free
      coulomb_friction: 0.05         # N at the wire end: pivot and wiper, a stated range
    potentiometer:
      resolution_bits: 12            # 10-bit ADC, oversampled 16x by the firmware
      electrical_travel: 5.934119456780721  # rad, 340 deg: "nearly 360 degree" [paper]
      counts_at_zero: 2048.0         # counts at joint angle 0 (mid-scale mounting)
      gain_error: 0.0                # relative error of counts per rad
      noise_counts: 0.5              # counts, standard deviation
      direction: 1                   # +1 or -1
