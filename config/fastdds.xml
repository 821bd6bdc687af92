<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS participant profile of the diffdesign nodes (the executables load it unless
  FASTDDS_DEFAULT_PROFILES_FILE is set). The only change from Fast DDS's defaults is a short
  participant lease: peers notice a killed node within 3 s instead of 20 s, so a batch whose
  simulator dies is re-run elsewhere (or fails) in seconds, and a restarted node's stale
  predecessor leaves the graph quickly. Announcements go out every 0.75 s.
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <participant profile_name="diffdesign_participant" is_default_profile="true">
      <rtps>
        <builtin>
          <discovery_config>
            <leaseDuration><sec>3</sec></leaseDuration>
            <leaseAnnouncement><nanosec>750000000</nanosec></leaseAnnouncement>
          </discovery_config>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
