<launch>
  <!-- The simulated servo: simulator + controller (+ bag recorder), in one namespace.
       ros2 launch bowden_servo_ros sim_servo.launch.xml namespace:=/left joint_name:=left_joint -->
  <arg name="namespace" default="/" description="Namespace of this servo's topics and nodes"/>
  <arg name="joint_name" default="servo_joint" description="Joint name in joint_command and joint_states"/>
  <arg name="record" default="true" description="Record the run with bag_recorder"/>
  <arg name="use_sim_time" default="false" description="Run the controller and recorder on /clock (set time_scale too)"/>
  <arg name="time_scale" default="1.0" description="Simulator sim seconds per wall second; not 1 publishes /clock"/>
  <arg name="simulator_params" default="$(find-pkg-share bowden_servo_ros)/config/simulator.yaml"/>
  <arg name="controller_params" default="$(find-pkg-share bowden_servo_ros)/config/controller.yaml"/>
  <arg name="recorder_params" default="$(find-pkg-share bowden_servo_ros)/config/bag_recorder.yaml"/>
  <group>
    <push-ros-namespace namespace="$(var namespace)"/>
    <node pkg="bowden_servo_ros" exec="simulator" name="simulator" output="screen">
      <param from="$(var simulator_params)"/>
      <param name="joint_name" value="$(var joint_name)"/>
      <param name="time_scale" value="$(var time_scale)"/>
    </node>
    <node pkg="bowden_servo_ros" exec="controller" name="controller" output="screen">
      <param from="$(var controller_params)"/>
      <param name="joint_name" value="$(var joint_name)"/>
      <param name="use_sim_time" value="$(var use_sim_time)"/>
    </node>
    <node pkg="bowden_servo_ros" exec="bag_recorder" name="bag_recorder" output="screen" if="$(var record)">
      <param from="$(var recorder_params)"/>
      <param name="use_sim_time" value="$(var use_sim_time)"/>
    </node>
  </group>
</launch>
