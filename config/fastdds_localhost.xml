<?xml version="1.0" encoding="UTF-8" ?>
<!-- Keep all DDS traffic of tests, CI and the demo on this machine: shared memory plus
     UDPv4 restricted to the loopback interface. Robots leave FASTDDS_DEFAULT_PROFILES_FILE
     unset and use their usual DDS configuration. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>mmdslam_shm</transport_id>
      <type>SHM</type>
      <!-- A 640x480 colour + float depth keyframe is ~2 MB: the default 512 KB segment
           would push every image onto UDP loopback. -->
      <segment_size>8388608</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>mmdslam_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="mmdslam_loopback" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>mmdslam_shm</transport_id>
        <transport_id>mmdslam_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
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
