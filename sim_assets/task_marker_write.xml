<!--
  Task (c) "grasp a marker and write a digit".
  * marker: free capsule 0.13 m long overall, r 0.008 m, 15 g, standing
    upright in a holder; site `marker_tip` at the writing end (the lowest
    point of the capsule while upright), `marker_top` at the other end.
    Its friction is low (a felt tip glides on paper) and its priority equals
    the finger pads', so marker-table contacts use the marker's friction and
    pad-marker contacts the pads' (MuJoCo mixes equal priorities by max).
  * holder: mocap body (moved by reset), four box walls around the marker,
    inner 0.021 x 0.021 m, 0.045 m high; the marker stands on the table.
  * paper: white sheet 0.15 x 0.21 m (mocap, visual only, contype 0, 1 mm);
    the marker tip rests on the table 1 mm below its top face. The sheet's
    local frame gives the digit frame: local x = digit right, local y =
    digit up (reset yaws it so that "up" points away from the robot).
  Ink: knowbody_jax.sim.tasks.InkTracker records the tip while it is within
  2 mm of the paper's top face and over the sheet.
-->
<mujoco model="task_marker_write">
  <include file="scene.xml"/>
  <!-- Soft friction lets a held object creep (~3 mm/s for the marker);
       the noslip pass removes it. C MuJoCo only: MJX ignores noslip. -->
  <option noslip_iterations="4"/>

  <default>
    <default class="holder">
      <geom type="box" rgba="0.3 0.3 0.35 1" friction="0.4 0.01 0.001" density="600"/>
    </default>
  </default>

  <worldbody>
    <body name="marker" pos="0.45 -0.2 0.066">
      <freejoint name="marker_free"/>
      <geom name="marker" type="capsule" fromto="0 0 -0.057 0 0 0.057" size="0.008" mass="0.015"
            rgba="0.1 0.2 0.75 1" friction="0.15 0.005 0.0001" priority="1"/>
      <geom name="marker_cap" type="capsule" fromto="0 0 0.03 0 0 0.058" size="0.0085"
            contype="0" conaffinity="0" density="0" rgba="0.05 0.05 0.1 1"/>
      <site name="marker_tip" pos="0 0 -0.065" size="0.002" rgba="0 0 0 1"/>
      <site name="marker_top" pos="0 0 0.065" size="0.002" rgba="1 1 1 1" group="4"/>
    </body>

    <body name="marker_holder" mocap="true" pos="0.45 -0.2 0">
      <geom name="holder_wall_px" class="holder" size="0.004 0.0145 0.0225" pos="0.0145 0 0.0225"/>
      <geom name="holder_wall_nx" class="holder" size="0.004 0.0145 0.0225" pos="-0.0145 0 0.0225"/>
      <geom name="holder_wall_py" class="holder" size="0.0185 0.004 0.0225" pos="0 0.0145 0.0225"/>
      <geom name="holder_wall_ny" class="holder" size="0.0185 0.004 0.0225" pos="0 -0.0145 0.0225"/>
    </body>

    <body name="paper" mocap="true" pos="0.5 0.1 0" euler="0 0 -1.5707963">
      <geom name="paper" type="box" size="0.075 0.105 0.0005" pos="0 0 0.0005"
            contype="0" conaffinity="0" density="0" rgba="0.98 0.98 0.98 1"/>
    </body>
  </worldbody>
</mujoco>
