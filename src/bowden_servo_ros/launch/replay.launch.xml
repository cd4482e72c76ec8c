<launch>
  <!-- Replay: a recorded joint_command stream drives the simulated servo again, on the bag's
       clock. Only joint_command is played, so the simulator and the controller produce
       everything else live; with record:=true the run is recorded anew.
       ros2 launch bowden_servo_ros replay.launch.xml bag:=runs/step_test record:=true -->
  <arg name="bag" description="Bag directory or .mcap file to replay"/>
  <arg name="namespace" default="/" description="Namespace of the servo the bag drives"/>
  <arg name="enclave" default="/bowden_servo" description="SROS2 enclave prefix: each node runs in ENCLAVE/NODE (used only with ROS_SECURITY_ENABLE=true); with namespace:=/x give /bowden_servo/x"/>
  <arg name="joint_name" default="servo_joint" description="Joint name in joint_command and joint_states"/>
  <arg name="record" default="false" description="Record the replayed run (opt-in): a new bag in the working directory"/>
  <arg name="rate" default="1.0" description="Playback rate, 0.1 .. 10"/>
  <arg name="loop" default="false" description="Play the bag again and again"/>
  <arg name="use_sim_time" default="false" description="Publish the bag's time on /clock (100 Hz) and run the controller and recorder on it"/>
  <arg name="clock" default="0.0" description="Rate of /clock from the bag, Hz; give 100.0 with use_sim_time"/>
  <arg name="simulator_params" default="$(find-pkg-share bowden_servo_ros)/config/simulator.yaml" description="Parameter file of the simulator (keyed /**/simulator, so it applies in any namespace)"/>
  <arg name="controller_params" default="$(find-pkg-share bowden_servo_ros)/config/controller.yaml" description="Parameter file of the controller (keyed /**/controller, so it applies in any namespace)"/>
  <arg name="player_params" default="$(find-pkg-share bowden_servo_ros)/config/bag_player.yaml" description="Parameter file of bag_player"/>
  <arg name="recorder_params" default="$(find-pkg-share bowden_servo_ros)/config/bag_recorder.yaml" description="Parameter file of bag_recorder, used with record:=true"/>
  <group>
    <push-ros-namespace namespace="$(var namespace)"/>
    <node pkg="bowden_servo_ros" exec="bag_player" name="bag_player" ros_args="--enclave $(var enclave)/bag_player" output="screen">
      <param from="$(var player_params)"/>
      <param name="bag" value="$(var bag)"/>
      <param name="rate" value="$(var rate)"/>
      <param name="loop" value="$(var loop)"/>
      <param name="topics" value="[joint_command]"/>
      <param name="clock" value="$(var clock)"/>
    </node>
    <node pkg="bowden_servo_ros" exec="simulator" name="simulator" ros_args="--enclave $(var enclave)/simulator" output="screen">
      <param from="$(var simulator_params)"/>
      <param name="joint_name" value="$(var joint_name)"/>
    </node>
    <node pkg="bowden_servo_ros" exec="controller" name="controller" ros_args="--enclave $(var enclave)/controller" output="screen">
      <param from="$(var controller_params)"/>
      <param name="joint_name" value="$(var joint_name)"/>
      <param name="use_sim_time" value="$(var use_sim_time)"/>
    </node>
    <node pkg="bowden_servo_ros" exec="bag_recorder" name="bag_recorder" ros_args="--enclave $(var enclave)/bag_recorder" output="screen" if="$(var record)">
      <param from="$(var recorder_params)"/>
      <param name="use_sim_time" value="$(var use_sim_time)"/>
    </node>
  </group>
</launch>
