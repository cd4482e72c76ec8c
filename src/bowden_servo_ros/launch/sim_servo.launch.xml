<launch>
  <!-- The simulated servo: simulator + controller (+ bag recorder with record:=true, estimator with estimate:=true), in one namespace.
       ros2 launch bowden_servo_ros sim_servo.launch.xml namespace:=/left joint_name:=left_joint -->
  <arg name="namespace" default="/" description="Namespace of this servo's topics and nodes"/>
  <arg name="enclave" default="/bowden_servo" description="SROS2 enclave prefix: each node runs in ENCLAVE/NODE (used only with ROS_SECURITY_ENABLE=true); with namespace:=/x give /bowden_servo/x"/>
  <arg name="joint_name" default="servo_joint" description="Joint name in joint_command and joint_states"/>
  <arg name="record" default="false" description="Record the run with bag_recorder (opt-in): a bag rosbag2_YYYY_MM_DD-HH_MM_SS in the working directory, or as the recorder file's output says"/>
  <arg name="use_sim_time" default="false" description="Run the controller and recorder on /clock (set time_scale too)"/>
  <arg name="time_scale" default="1.0" description="Simulator sim seconds per wall second; not 1 publishes /clock"/>
  <arg name="simulator_params" default="$(find-pkg-share bowden_servo_ros)/config/simulator.yaml" description="Parameter file of the simulator (keyed /**/simulator, so it applies in any namespace)"/>
  <arg name="controller_params" default="$(find-pkg-share bowden_servo_ros)/config/controller.yaml" description="Parameter file of the controller (keyed /**/controller, so it applies in any namespace)"/>
  <arg name="recorder_params" default="$(find-pkg-share bowden_servo_ros)/config/bag_recorder.yaml" description="Parameter file of bag_recorder, used with record:=true"/>
  <arg name="estimate" default="false" description="Run the estimator too (opt-in): the wire temperature and phase fraction on servo/estimate"/>
  <arg name="estimator_params" default="$(find-pkg-share bowden_servo_ros)/config/estimator.yaml" description="Parameter file of the estimator, used with estimate:=true"/>
  <group>
    <push-ros-namespace namespace="$(var namespace)"/>
    <node pkg="bowden_servo_ros" exec="simulator" name="simulator" ros_args="--enclave $(var enclave)/simulator" output="screen">
      <param from="$(var simulator_params)"/>
      <param name="joint_name" value="$(var joint_name)"/>
      <param name="time_scale" value="$(var time_scale)"/>
    </node>
    <node pkg="bowden_servo_ros" exec="controller" name="controller" ros_args="--enclave $(var enclave)/controller" output="screen">
      <param from="$(var controller_params)"/>
      <param name="joint_name" value="$(var joint_name)"/>
      <param name="use_sim_time" value="$(var use_sim_time)"/>
    </node>
    <node pkg="bowden_servo_ros" exec="estimator" name="estimator" ros_args="--enclave $(var enclave)/estimator" output="screen" if="$(var estimate)">
      <param from="$(var estimator_params)"/>
      <param name="joint_name" value="$(var joint_name)"/>
      <param name="use_sim_time" value="$(var use_sim_time)"/>
    </node>
    <node pkg="bowden_servo_ros" exec="bag_recorder" name="bag_recorder" ros_args="--enclave $(var enclave)/bag_recorder" output="screen" if="$(var record)">
      <param from="$(var recorder_params)"/>
      <param name="use_sim_time" value="$(var use_sim_time)"/>
    </node>
  </group>
</launch>
