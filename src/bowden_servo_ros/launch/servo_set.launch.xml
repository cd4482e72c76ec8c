<launch>
  <!-- A servo set: one simulator (or, with hardware:=true, one hardware_interface) per microcontroller and one controller for all joints, the joints listed in one YAML (config/servo_set.yaml).
       ros2 launch bowden_servo_ros servo_set.launch.xml namespace:=/hand
       ros2 launch bowden_servo_ros servo_set.launch.xml hardware:=true hand_port:=/dev/ttyACM0 wrist_port:=/dev/ttyACM1
       With SROS2, make the keys from config/security/bowden_servo_set.policy.xml (its simulator_* and hardware_interface_* enclaves). -->
  <arg name="namespace" default="/" description="Namespace of the set's topics and nodes"/>
  <arg name="enclave" default="/bowden_servo" description="SROS2 enclave prefix: each node runs in ENCLAVE/NODE (used only with ROS_SECURITY_ENABLE=true)"/>
  <arg name="set" default="$(find-pkg-share bowden_servo_ros)/config/servo_set.yaml" description="The set: each simulator's joints (one simulator per microcontroller group, keyed /**/simulator_hand and /**/simulator_wrist: their parameter file, the rest at the defaults config/simulator.yaml lists) and the controller's, with per-joint values"/>
  <arg name="hardware" default="false" description="Drive the real microcontrollers through one hardware_interface each (hardware_interface_hand, hardware_interface_wrist) instead of simulating them"/>
  <arg name="hand_port" default="/dev/ttyACM0" description="With hardware:=true, the serial port of the hand's microcontroller"/>
  <arg name="wrist_port" default="/dev/ttyACM1" description="With hardware:=true, the serial port of the wrist's microcontroller"/>
  <arg name="record" default="false" description="Record the run with bag_recorder (opt-in): a bag rosbag2_YYYY_MM_DD-HH_MM_SS in the working directory, or as the recorder file's output says"/>
  <arg name="use_sim_time" default="false" description="Run the controller and recorder on /clock (the simulators run in real time: two of them cannot both own /clock)"/>
  <arg name="controller_params" default="$(find-pkg-share bowden_servo_ros)/config/controller.yaml" description="Parameter file of the controller's shared values (keyed /**/controller)"/>
  <arg name="recorder_params" default="$(find-pkg-share bowden_servo_ros)/config/bag_recorder.yaml" description="Parameter file of bag_recorder, used with record:=true"/>
  <group>
    <push-ros-namespace namespace="$(var namespace)"/>
    <node pkg="bowden_servo_ros" exec="simulator" name="simulator_hand" ros_args="--enclave $(var enclave)/simulator_hand" output="screen" unless="$(var hardware)">
      <param from="$(var set)"/>
    </node>
    <node pkg="bowden_servo_ros" exec="simulator" name="simulator_wrist" ros_args="--enclave $(var enclave)/simulator_wrist" output="screen" unless="$(var hardware)">
      <param from="$(var set)"/>
    </node>
    <node pkg="bowden_servo_ros" exec="hardware_interface" name="hardware_interface_hand" ros_args="--enclave $(var enclave)/hardware_interface_hand" output="screen" if="$(var hardware)">
      <param from="$(var set)"/>
      <param name="port" value="$(var hand_port)"/>
      <param name="autostart" value="true"/>
      <param name="use_sim_time" value="$(var use_sim_time)"/>
    </node>
    <node pkg="bowden_servo_ros" exec="hardware_interface" name="hardware_interface_wrist" ros_args="--enclave $(var enclave)/hardware_interface_wrist" output="screen" if="$(var hardware)">
      <param from="$(var set)"/>
      <param name="port" value="$(var wrist_port)"/>
      <param name="autostart" value="true"/>
      <param name="use_sim_time" value="$(var use_sim_time)"/>
    </node>
    <node pkg="bowden_servo_ros" exec="controller" name="controller" ros_args="--enclave $(var enclave)/controller" output="screen">
      <param from="$(var controller_params)"/>
      <param from="$(var set)"/>
      <param name="use_sim_time" value="$(var use_sim_time)"/>
    </node>
    <node pkg="bowden_servo_ros" exec="bag_recorder" name="bag_recorder" ros_args="--enclave $(var enclave)/bag_recorder" output="screen" if="$(var record)">
      <param from="$(var recorder_params)"/>
      <param name="use_sim_time" value="$(var use_sim_time)"/>
    </node>
  </group>
</launch>
