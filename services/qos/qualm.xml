<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Qualm's QoS profiles (Fast DDS 2.9). Loaded by name from services/common (dds.hpp).

  Two kinds of topic:
  - stream (Observation, PolicyOutput): reliable, keep-last. Writers are
    transient-local with 512 samples per robot, for the recorders (storage, and the
    uncertainty service's PolicyOutput reader) to catch up after a restart; the readers
    that act on samples (policy, robot) are volatile: the newest matters to them.
  - state (EpisodeEvent, Uncertainty, FailureAlert, ServiceStatus): reliable,
    transient-local, so a storage service restarted mid-run catches up on what it
    missed while down, up to the writers' history depth per robot (1024: 25 s of a
    full-speed lock-step robot's scores).

  Resource limits are explicit: Fast DDS 2.9 defaults to 10 instances, and one
  instance is one robot, so a fleet needs more. max_samples = instances * depth.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <!-- UDPv4 only, also between processes of one host, where Fast DDS's builtin pair
         would use shared memory. A process killed with SIGKILL while it handled a message
         leaves its shared-memory port looking alive: its restarted successor (a unit's
         Restart=on-failure) takes the same port number, matches, and receives nothing, as
         its peers keep writing into the dead port (eProsima/Fast-DDS#2811, #5053; test
         Transport.ReaderRestartedAfterSigkillReceives). UDP sends do not block: with a
         peer's link down, a blocking send waited about 3 s each time in the writing thread
         (a robot's control loop; measured by tests/multihost), while a non-blocking one
         drops the datagram and the reliable protocol resends it once the link is back. -->
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>qualm.udpv4</transport_id>
        <type>UDPv4</type>
        <non_blocking_send>true</non_blocking_send>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="qualm.participant">
      <rtps>
        <name>qualm</name>
        <allocation>
          <max_user_data>256</max_user_data>
        </allocation>
        <userTransports>
          <transport_id>qualm.udpv4</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>

    <!-- Stream writers keep the last 512 samples per robot for late joiners: a storage
         (or uncertainty) service that restarts within about 12 s of a full-speed
         lock-step robot (40 queries/s), or 100 s of a 20 Hz one (5 queries/s), gets every
         observation and chunk it missed. About 12 MB per robot for observations with two
         64 x 64 frames. Readers that act on samples (the policy, the robot) stay volatile,
         so they never see stale ones. -->
    <data_writer profile_name="qualm.stream.writer">
      <topic>
        <historyQos><kind>KEEP_LAST</kind><depth>512</depth></historyQos>
        <resourceLimitsQos>
          <max_samples>131072</max_samples>
          <max_instances>256</max_instances>
          <max_samples_per_instance>512</max_samples_per_instance>
          <allocated_samples>64</allocated_samples>
        </resourceLimitsQos>
      </topic>
      <qos>
        <reliability><kind>RELIABLE</kind></reliability>
        <durability><kind>TRANSIENT_LOCAL</kind></durability>
      </qos>
      <times>
        <!-- Fast DDS repairs a sample that a late-matched reader missed at the next
             heartbeat (default every 3 s); 100 ms keeps a fresh episode's start event
             from arriving seconds after its first policy outputs. -->
        <initialHeartbeatDelay><sec>0</sec><nanosec>10000000</nanosec></initialHeartbeatDelay>
        <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
      </times>
      <historyMemoryPolicy>PREALLOCATED_WITH_REALLOC</historyMemoryPolicy>
    </data_writer>
    <data_reader profile_name="qualm.stream.reader">
      <topic>
        <historyQos><kind>KEEP_LAST</kind><depth>8</depth></historyQos>
        <resourceLimitsQos>
          <max_samples>2048</max_samples>
          <max_instances>256</max_instances>
          <max_samples_per_instance>8</max_samples_per_instance>
          <allocated_samples>64</allocated_samples>
        </resourceLimitsQos>
      </topic>
      <qos>
        <reliability><kind>RELIABLE</kind></reliability>
        <durability><kind>VOLATILE</kind></durability>
      </qos>
      <historyMemoryPolicy>PREALLOCATED_WITH_REALLOC</historyMemoryPolicy>
    </data_reader>

    <!-- The storage service's stream readers. A reliable writer does not wait for a slow
         reader's take(): with keep-last 8 on the reader, a recorder that fell 8 samples
         behind a lock-step robot (e.g. busy encoding frames on a loaded machine) lost the
         oldest. 512 per robot gives it seconds, and transient-local durability gives a
         restarted recorder the writers' history; what is lost anyway is counted
         (missing_chunks / missing_observations, docs/storage.md). The uncertainty
         service reads PolicyOutput with this profile too: it scores every step. -->
    <data_reader profile_name="qualm.stream.recorder">
      <topic>
        <historyQos><kind>KEEP_LAST</kind><depth>512</depth></historyQos>
        <resourceLimitsQos>
          <max_samples>131072</max_samples>
          <max_instances>256</max_instances>
          <max_samples_per_instance>512</max_samples_per_instance>
          <allocated_samples>64</allocated_samples>
        </resourceLimitsQos>
      </topic>
      <qos>
        <reliability><kind>RELIABLE</kind></reliability>
        <durability><kind>TRANSIENT_LOCAL</kind></durability>
      </qos>
      <historyMemoryPolicy>PREALLOCATED_WITH_REALLOC</historyMemoryPolicy>
    </data_reader>

    <data_writer profile_name="qualm.state.writer">
      <topic>
        <historyQos><kind>KEEP_LAST</kind><depth>1024</depth></historyQos>
        <resourceLimitsQos>
          <max_samples>262144</max_samples>
          <max_instances>256</max_instances>
          <max_samples_per_instance>1024</max_samples_per_instance>
          <allocated_samples>256</allocated_samples>
        </resourceLimitsQos>
      </topic>
      <qos>
        <reliability><kind>RELIABLE</kind></reliability>
        <durability><kind>TRANSIENT_LOCAL</kind></durability>
      </qos>
      <times>
        <!-- Fast DDS repairs a sample that a late-matched reader missed at the next
             heartbeat (default every 3 s); 100 ms keeps a fresh episode's start event
             from arriving seconds after its first policy outputs. -->
        <initialHeartbeatDelay><sec>0</sec><nanosec>10000000</nanosec></initialHeartbeatDelay>
        <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
      </times>
      <historyMemoryPolicy>PREALLOCATED_WITH_REALLOC</historyMemoryPolicy>
    </data_writer>
    <data_reader profile_name="qualm.state.reader">
      <topic>
        <historyQos><kind>KEEP_LAST</kind><depth>256</depth></historyQos>
        <resourceLimitsQos>
          <max_samples>65536</max_samples>
          <max_instances>256</max_instances>
          <max_samples_per_instance>256</max_samples_per_instance>
          <allocated_samples>256</allocated_samples>
        </resourceLimitsQos>
      </topic>
      <qos>
        <reliability><kind>RELIABLE</kind></reliability>
        <durability><kind>TRANSIENT_LOCAL</kind></durability>
      </qos>
      <historyMemoryPolicy>PREALLOCATED_WITH_REALLOC</historyMemoryPolicy>
    </data_reader>

    <!-- The storage service's Uncertainty reader: deep enough to hold a restart's catch-up
         (the writers' 256 per robot) plus what keeps arriving while the stream histories
         (512 samples per robot) are stored. -->
    <data_reader profile_name="qualm.state.recorder">
      <topic>
        <historyQos><kind>KEEP_LAST</kind><depth>4096</depth></historyQos>
        <resourceLimitsQos>
          <max_samples>1048576</max_samples>
          <max_instances>256</max_instances>
          <max_samples_per_instance>4096</max_samples_per_instance>
          <allocated_samples>256</allocated_samples>
        </resourceLimitsQos>
      </topic>
      <qos>
        <reliability><kind>RELIABLE</kind></reliability>
        <durability><kind>TRANSIENT_LOCAL</kind></durability>
      </qos>
      <historyMemoryPolicy>PREALLOCATED_WITH_REALLOC</historyMemoryPolicy>
    </data_reader>
  </profiles>
</dds>
