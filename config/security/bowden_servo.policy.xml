<?xml version="1.0" encoding="UTF-8"?>
<!-- SROS2 access-control policy of bowden_servo: the servo nodes, one enclave each.
     Servo namespaces: /; enclaves /bowden_servo<namespace>/<node>.
     Written by the security_policy command; regenerate it rather than edit it:
     test/test_security_policy.py holds the shipped files to the generator, and the
     generator to the endpoints the running nodes create. -->
<policy version="0.2.0">
  <enclaves>
    <enclave path="/bowden_servo/simulator">
      <profiles>
        <profile ns="/" node="simulator">
          <topics publish="ALLOW">
            <topic>/clock</topic>
            <topic>/diagnostics</topic>
            <topic>/parameter_events</topic>
            <topic>/rosout</topic>
            <topic>joint_states</topic>
            <topic>servo/state</topic>
            <topic>simulator/truth</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>servo/heater_command</topic>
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
    <enclave path="/bowden_servo/controller">
      <profiles>
        <profile ns="/" node="controller">
          <topics publish="ALLOW">
            <topic>/diagnostics</topic>
            <topic>/parameter_events</topic>
            <topic>/rosout</topic>
            <topic>controller/state</topic>
            <topic>servo/heater_command</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/clock</topic>
            <topic>joint_command</topic>
            <topic>joint_states</topic>
            <topic>joint_trajectory</topic>
            <topic>servo/state</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/describe_parameters</service>
            <service>~/enable</service>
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
    <enclave path="/bowden_servo/hardware_interface">
      <profiles>
        <profile ns="/" node="hardware_interface">
          <topics publish="ALLOW">
            <topic>/diagnostics</topic>
            <topic>/parameter_events</topic>
            <topic>/rosout</topic>
            <topic>joint_states</topic>
            <topic>servo/state</topic>
            <topic>~/transition_event</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/clock</topic>
            <topic>servo/heater_command</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/change_state</service>
            <service>~/describe_parameters</service>
            <service>~/get_available_states</service>
            <service>~/get_available_transitions</service>
            <service>~/get_parameter_types</service>
            <service>~/get_parameters</service>
            <service>~/get_state</service>
            <service>~/get_transition_graph</service>
            <service>~/get_type_description</service>
            <service>~/list_parameters</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/bowden_servo/bag_recorder">
      <profiles>
        <profile ns="/" node="bag_recorder">
          <topics publish="ALLOW">
            <topic>/parameter_events</topic>
            <topic>/rosout</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/clock</topic>
            <topic>/diagnostics</topic>
            <topic>controller/state</topic>
            <topic>joint_command</topic>
            <topic>joint_states</topic>
            <topic>joint_trajectory</topic>
            <topic>servo/estimate</topic>
            <topic>servo/heater_command</topic>
            <topic>servo/state</topic>
            <topic>simulator/truth</topic>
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
            <service>~/split</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/bowden_servo/estimator">
      <profiles>
        <profile ns="/" node="estimator">
          <topics publish="ALLOW">
            <topic>/diagnostics</topic>
            <topic>/parameter_events</topic>
            <topic>/rosout</topic>
            <topic>servo/estimate</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/clock</topic>
            <topic>servo/state</topic>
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
