# Parameters of the `hardware_interface` node: the real servo on its serial link
# (firmware/PROTOCOL.md), a lifecycle node (configure, then activate).
#   ros2 run bowden_servo_ros hardware_interface --ros-args \
#     --params-file config/hardware_interface.yaml -p port:=/dev/serial/by-id/usb-...
# Units are SI, angles in rad. Every value here is the declared default; "live" ones can be
# set while the node runs, the others are read-only. The safety ones ("safety") are bounded by
# the firmware's compiled ceilings and can be set only while the node is not active.
/**/hardware_interface:  # any namespace: /hardware_interface, /left/hardware_interface, ...
  ros__parameters:
    joint_name: servo_joint          # shared by every node of one servo
    # One MCU's heater channels: joint i on channel i (at most 6; the board's HELLO_ACK must
    # count as many). [] = the single joint joint_name. With joints, servo/state is a
    # ServoStateArray and servo/heater_command a HeaterCommandArray (entries of other joints
    # are ignored), and the per-channel values below (timeouts.heater_command, velocity_filter,
    # mcu.*, limits.*, calibration.*) may be set per joint:
    #   joints: [thumb, index]
    #   thumb: {calibration: {zero_counts: 2010.0}, limits: {position_max: 0.6}}
    joints: []
    autostart: false                 # true: configure and activate at start (launch files);
                                     # false: wait for lifecycle transitions
    # Your board's stable name: ls /dev/serial/by-id/ (a ttyACM number can change on replug).
    port: /dev/serial/by-id/usb-Arduino__www.arduino.cc__0043_SERIAL-if00
    baud: 250000                     # bit/s, 8N1: what the firmware runs (protocol version 4)
    feedback_rate: 200.0             # Hz, asked of the MCU (10-200, whole); joint_states and
                                     # servo/state follow it; 200 Hz uses 59 % of the line
                                     # MCU->host with one channel, 49 % with six (PROTOCOL.md)
    velocity_filter: 0.02            # s, live: low-pass on the differentiated angle; 1 count
                                     # of pot noise is 0.3 rad/s raw at 200 Hz
    diagnostics_period: 1.0          # s
    timeouts:
      handshake: 3.0                 # s of HELLOs: opening an Uno's port resets it and its
                                     # bootloader takes 1-2 s before the firmware answers
      feedback: 0.05                 # s, safety: 10 periods at 200 Hz without fresh feedback =
                                     # link lost, heater off, new handshake (2 periods-0.25 s)
      feedback_age: 0.025            # s, safety: a FEEDBACK older than this by the MCU's clock
                                     # (5 periods at 200 Hz) is stale: dropped, counted on
                                     # /diagnostics, never published (2 periods-timeouts.feedback)
      heater_command: 0.1            # s, safety: an older servo/heater_command means duty 0;
                                     # as the simulator's safety.command_timeout (<= 0.25)
    reconnect:                       # reopening a failed (unplugged) port
      backoff_min: 0.05              # s, first wait; it doubles after each failure ...
      backoff_max: 0.5               # s, ... up to this, so a port that returns is back
                                     # within ~0.5 s
    mcu:                             # sent in SET_CONFIG at every handshake, and when changed
      watchdog_timeout: 0.1          # s, safety: the MCU cuts the heater when SET_DUTY stops
                                     # this long (the host sends one at least every 25 ms);
                                     # firmware ceiling 0.25 s
      duty_max: 1.0                  # safety: duty cap; 1 as the controller and simulator
                                     # assume, the thermal budget below guards the wire (the
                                     # MCU lowers the duty itself above 13 V: 41.5 W at most)
      thermal_limit: 100.0           # K, safety: the wire's rise above ambient, as the MCU
                                     # models it on two nodes (wire, tube) from d V^2 / R_A and
                                     # the supply it measures, at which it cuts the heater
                                     # (firmware/PROTOCOL.md). 100 K is the firmware ceiling:
                                     # full power held trips above 5.9 V, the controller's
                                     # moves peak at 66 K; lower is stricter
      pot_open_below: 16             # counts, live: below = POT_OPEN (wiper or track open)
      pot_shorted_above: 4079        # counts, live: above = POT_SHORTED
    limits:                          # live
      position_min: -0.87            # rad (-50 deg): below, diagnostics warn (calibration?)
      position_max: 0.87             # rad (+50 deg): no heating above; the stroke ends at
                                     # +45 deg and more heat only strains the wire
    calibration:                     # angle = direction (counts - zero_counts) / counts_per_radian
      # These match the MCU emulator's potentiometer (mid-scale, 340 deg track, 12 bits).
      # A REAL SERVO MUST BE CALIBRATED (procedure: core/link/hardware_link.py, Calibration).
      # counts_per_radian 0 = not calibrated: the node configures but refuses to activate.
      # Live while the node is not active.
      zero_counts: 2048.0            # counts at joint angle 0 (mid-stroke)
      counts_per_radian: 690.0771091355061  # counts/rad: 4095 / 340 deg
      direction: 1                   # +1: counts rise with the angle; -1: they fall
