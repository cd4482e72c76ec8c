<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile that keeps all of the stack's DDS traffic on 127.0.0.1.
  Used by the tests, the benchmarks and the simulated main job (through
  FASTDDS_DEFAULT_PROFILES_FILE, set by .ci/ros and test/conftest.py).
  On a real robot network do not set it, and DDS behaves as usual.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>loopback_shm</transport_id>
        <type>SHM</type>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>loopback_udp</transport_id>
        <type>UDPv4</type>
        <!-- Discovery goes by unicast to the initial peer's ports of participant ids
             0 .. range-1; the default range of 4 left the fifth process of a run unseen by
             the others (several servos in one graph). -->
        <maxInitialPeersRange>64</maxInitialPeersRange>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="bowden_servo_loopback" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>loopback_shm</transport_id>
          <transport_id>loopback_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
          <metatrafficUnicastLocatorList>
            <locator>
              <udpv4>
                <address>127.0.0.1</address>
              </udpv4>
            </locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator>
              <udpv4>
                <address>127.0.0.1</address>
              </udpv4>
            </locator>
          </initialPeersList>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
