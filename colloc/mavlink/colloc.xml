<?xml version="1.0"?>
<!-- colloc dialect: the common set plus the two messages units exchange.
     Ids 42740-42742 collide with nothing in pymavlink's `all` dialect (tests/mavlink check). -->
<mavlink>
  <include>common.xml</include>
  <version>3</version>
  <dialect>0</dialect>
  <enums>
    <enum name="COLLOC_OBS_FLAGS" bitmask="true">
      <description>Qualifiers of one range/bearing observation.</description>
      <entry value="1" name="COLLOC_OBS_FLAGS_RANGE_VALID">
        <description>The range came from the lidar (not extrapolated).</description>
      </entry>
      <entry value="2" name="COLLOC_OBS_FLAGS_BEARING_VALID">
        <description>The bearing came from the tracker and servo encoder.</description>
      </entry>
      <entry value="4" name="COLLOC_OBS_FLAGS_SIMULATED">
        <description>Produced by the simulator, not by hardware.</description>
      </entry>
      <entry value="8" name="COLLOC_OBS_FLAGS_BEAM_LEAK">
        <description>Range past the beam-divergence limit (background may leak into it).</description>
      </entry>
    </enum>
    <enum name="COLLOC_TRACK_STATE">
      <description>What a unit's controller is doing.</description>
      <entry value="0" name="COLLOC_TRACK_STATE_IDLE">
        <description>Not started.</description>
      </entry>
      <entry value="1" name="COLLOC_TRACK_STATE_SEARCH">
        <description>Sweeping the servo, no target in view.</description>
      </entry>
      <entry value="2" name="COLLOC_TRACK_STATE_TRACK">
        <description>At least one target tracked and ranged.</description>
      </entry>
      <entry value="3" name="COLLOC_TRACK_STATE_LOST">
        <description>Targets lost, re-acquiring.</description>
      </entry>
      <entry value="4" name="COLLOC_TRACK_STATE_FAULT">
        <description>A device fault stops measurement.</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="42740" name="COLLOC_OBSERVATION">
      <description>One range/bearing measurement from an observer unit to a target unit (unit id = MAVLink system id).</description>
      <field type="uint64_t" name="t_capture_us" units="us">Capture time of the measurement (UNIX epoch or shared swarm clock).</field>
      <field type="float" name="range_m" units="m">Centre-to-centre range.</field>
      <field type="float" name="bearing_rad" units="rad">Bearing counter-clockwise from the observer's heading, wrapped to (-pi, pi].</field>
      <field type="float" name="var_range_m2">Variance of range_m [m^2].</field>
      <field type="float" name="var_bearing_rad2">Variance of bearing_rad [rad^2].</field>
      <field type="uint8_t" name="observer">Observer unit id.</field>
      <field type="uint8_t" name="target">Target unit id.</field>
      <field type="uint8_t" name="flags" enum="COLLOC_OBS_FLAGS" display="bitmask">Qualifiers.</field>
    </message>
    <message id="42741" name="COLLOC_UNIT_STATUS">
      <description>Health of one colloc unit: fault counters, tracking state and rates.</description>
      <field type="uint64_t" name="time_us" units="us">Time of this report.</field>
      <field type="uint32_t" name="frames">Camera frames processed since start.</field>
      <field type="uint32_t" name="observations">Observations emitted since start.</field>
      <field type="uint32_t" name="lidar_faults">Lidar faults (timeouts, invalid signal) since start.</field>
      <field type="uint32_t" name="servo_faults">Servo faults (error bytes, timeouts) since start.</field>
      <field type="uint32_t" name="camera_faults">Camera read failures since start.</field>
      <field type="uint32_t" name="rejected">Packets dropped by this unit's listener (unsigned, bad signature, replayed, malformed).</field>
      <field type="float" name="frame_rate_hz" units="Hz">Recent camera frame rate.</field>
      <field type="float" name="obs_rate_hz" units="Hz">Recent observation rate.</field>
      <field type="uint8_t" name="unit_id">Reporting unit id.</field>
      <field type="uint8_t" name="state" enum="COLLOC_TRACK_STATE">Controller state.</field>
      <field type="uint8_t" name="targets_tracked">Targets currently tracked.</field>
    </message>
    <message id="42742" name="COLLOC_FUSED_POSE">
      <description>A fusion node's estimate of one unit's planar pose in the colloc world frame (x east, y north, phi CCW from +x), at full precision: what replay compares bit for bit.</description>
      <field type="uint64_t" name="t_us" units="us">Time the estimate is predicted to.</field>
      <field type="uint64_t" name="t_request_us" units="us">Time the estimate was asked for.</field>
      <field type="double" name="x_m" units="m">East.</field>
      <field type="double" name="y_m" units="m">North.</field>
      <field type="double" name="phi_rad" units="rad">Heading, CCW from east.</field>
      <field type="double[6]" name="cov">Covariance upper triangle over (x, y, phi): xx, xy, xphi, yy, yphi, phiphi.</field>
      <field type="double" name="vel_x_mps" units="m/s">East velocity.</field>
      <field type="double" name="vel_y_mps" units="m/s">North velocity.</field>
      <field type="uint8_t" name="unit_id">Unit the estimate is of.</field>
      <field type="uint8_t" name="reset_counter">Bumped on every jump of the estimate.</field>
      <field type="uint8_t" name="valid">1 while tracked, 0 when lost.</field>
    </message>
    <message id="42743" name="COLLOC_ODOMETRY">
      <description>A unit's own robot's wheel odometry (forward speed and yaw rate), for fusion nodes that run the odometry motion model.</description>
      <field type="uint64_t" name="t_us" units="us">Time of the sample (UNIX epoch).</field>
      <field type="float" name="v_mps" units="m/s">Forward speed of the robot.</field>
      <field type="float" name="omega_radps" units="rad/s">Yaw rate, counter-clockwise.</field>
      <field type="uint8_t" name="unit_id">Unit (robot) the odometry is of; equals the sender's system id.</field>
    </message>
  </messages>
</mavlink>
