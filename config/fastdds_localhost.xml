<?xml version="1.0" encoding="UTF-8" ?>
<!--
  beatup: what ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST does in rmw_fastrtps, on UDP alone.

  rmw_fastrtps adds Fast DDS's shared-memory transport under LOCALHOST, and that transport
  stalls the whole process for about 1/3 s whenever a participant joins (docs/realtime.md).
  beatup_common.dds loads this file (FASTRTPS_DEFAULT_PROFILES_FILE) with the range set to
  SYSTEM_DEFAULT, so that rmw_fastrtps leaves the transports to it:
  - one UDPv4 transport, bound to the loopback interface, no shared memory;
  - discovery by unicast only (no multicast locator): announcements go to the participant
    ports of 127.0.0.1, for up to 32 participants on the host (as rmw_fastrtps does).
  Your own profile (FASTRTPS_DEFAULT_PROFILES_FILE) replaces this one; BEATUP_DDS_PROFILE=off
  keeps the stock transports.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>beatup_udpv4_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
      <maxInitialPeersRange>32</maxInitialPeersRange>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="beatup_localhost_udp" is_default_profile="true">
    <rtps>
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
      <userTransports>
        <transport_id>beatup_udpv4_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
