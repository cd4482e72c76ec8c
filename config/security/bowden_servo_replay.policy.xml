<?xml version="1.0" encoding="UTF-8"?>
<!-- SROS2 access-control policy of bowden_servo: bag_player and excite only. They drive the heater (the player
     publishes every topic it plays, servo/heater_command included; excite heats
     open loop): keep them out of a production keystore.
     Servo namespaces: /; enclaves /bowden_servo<namespace>/<node>.
     Written by the security_policy command; regenerate it rather than edit it:
     test/test_security_policy.py holds the shipped files to the generator, and the
     generator to the endpoints the running nodes create. -->
<policy version="0.2.0">
  <enclaves>
    <enclave path="/bowden_servo/bag_player">
      <profiles>
        <profile ns="/" node="bag_player">
          <topics publish="ALLOW">
            <topic>/clock</topic>
            <topic>/diagnostics</topic>
            <topic>/parameter_events</topic>
            <topic>/rosout</topic>
            <topic>controller/state</topic>
            <topic>joint_command</topic>
            <topic>joint_states</topic>
            <topic>joint_trajectory</topic>
            <topic>servo/estimate</topic>
            <topic>servo/heater_command</topic>
            <topic>servo/state</topic>
            <topic>simulator/truth</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/clock</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
            <service>~/get_parameters</service>
            <service>~/get_type_description</service>
            <service>~/list_parameters</service>
            <service>~/pause</service>
            <service>~/resume</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/bowden_servo/excite">
      <profiles>
        <profile ns="/" node="excite">
          <topics publish="ALLOW">
            <topic>/diagnostics</topic>
            <topic>/parameter_events</topic>
            <topic>/rosout</topic>
            <topic>servo/heater_command</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/clock</topic>
            <topic>joint_states</topic>
            <topic>servo/state</topic>
            <topic>simulator/truth</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
            <service>~/get_parameters</service>
            <service>~/get_type_description</service>
            <service>~/list_parameters</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
          </services>
        </profile>
      </profiles>
    </enclave>
  </enclaves>
</policy>
