# A servo set: twelve joints of a hand and wrist on two microcontrollers (six heater channels
# each, the firmware's most), simulated by one simulator per microcontroller and driven by one
# controller serving every joint (launch/servo_set.launch.xml). Each simulator takes the
# entries of its own joints from the controller's HeaterCommandArray; the controller reads
# both simulators' joint_states. This is the simulators' parameter file (a file keyed
# /**/simulator would not apply to simulator_hand): a value not given is the default that
# config/simulator.yaml lists. The controller takes config/controller.yaml, then this. A
# joint's own values go under its name.
#   ros2 launch bowden_servo_ros servo_set.launch.xml
/**/simulator_hand:  # microcontroller 1: the five fingers' flexors and the thumb's opposition
  ros__parameters:
    joints: [thumb, thumb_opposition, index, middle, ring, little]
    little:                          # the shortest finger: a lighter band load
      plant:
        load_torque: -0.005          # N m, helps the wire
/**/simulator_wrist:  # microcontroller 2: the wrist and the fingers' spreading
  ros__parameters:
    joints: [wrist_flexion, wrist_deviation, index_spread, middle_spread, ring_spread,
             little_spread]
    seed: 6                          # joint i's noise seed is 6 + i: none shares hand's
    wrist_flexion:                   # carries the hand: a load against heating
      plant:
        load_torque: 0.02            # N m
    wrist_deviation:
      plant:
        load_torque: 0.01            # N m
# With hardware:=true, one hardware interface per microcontroller instead: joint i on heater
# channel i of its board (the firmware built with CHANNELS=6), the ports from the launch file.
/**/hardware_interface_hand:
  ros__parameters:
    joints: [thumb, thumb_opposition, index, middle, ring, little]
/**/hardware_interface_wrist:
  ros__parameters:
    joints: [wrist_flexion, wrist_deviation, index_spread, middle_spread, ring_spread,
             little_spread]
/**/controller:
  ros__parameters:
    joints: [thumb, thumb_opposition, index, middle, ring, little, wrist_flexion,
             wrist_deviation, index_spread, middle_spread, ring_spread, little_spread]
