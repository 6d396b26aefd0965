<!--
  Minimal MJX push scene for batched stress studies (e.g. the rules issue's
  revision study: a fingertip approaches an object that translates only on
  contact). FR3 + gripper (fr3.xml: the arm's capsules do not collide), one
  table box and one free box object; the only colliding geoms are the two
  finger pads, the object and the table, so MJX allocates few contact slots.
  No floor, no landmarks (analytic landmark projection serves batched
  studies); one material because mjx.ray needs at least one.
  Keyframe `ready`: arm ready pose, fingers open, object 0.5 m in front.
  qpos = 7 arm + 2 fingers + 7 object (pos, quat wxyz) = 16.
-->
<mujoco model="push_mjx">
  <include file="fr3.xml"/>

  <option timestep="0.002" integrator="implicitfast" cone="pyramidal" solver="Newton"
          iterations="4" ls_iterations="8"/>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.78 0.72 0.62" rgb2="0.62 0.55 0.45"
             width="64" height="64"/>
    <material name="table_mat" texture="grid" texrepeat="6 6"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0.4 0 2.0" dir="0 0 -1" directional="true" castshadow="false"/>
    <geom name="table" type="box" size="0.65 0.7 0.02" pos="0.45 0 -0.02" material="table_mat"
          friction="0.8 0.01 0.001" contype="1" conaffinity="1"/>
    <camera name="left" pos="1.05 0.75 0.7" fovy="70"
            xyaxes="-0.755689 0.654931 0.000000 -0.317457 -0.366296 0.874671"/>
    <camera name="right" pos="1.05 -0.75 0.7" fovy="70"
            xyaxes="0.755689 0.654931 -0.000000 -0.317457 0.366296 0.874671"/>
    <body name="object" pos="0.5 0 0.025">
      <freejoint name="object_free"/>
      <geom name="object" type="box" size="0.025 0.025 0.025" mass="0.2" rgba="0.85 0.3 0.1 1"
            friction="0.6 0.01 0.001" condim="3"/>
    </body>
  </worldbody>

  <keyframe>
    <key name="ready"
         qpos="0 -0.785398163 0 -2.35619449 0 1.57079633 0.785398163 0.0447 0.0447 0.5 0 0.025 1 0 0 0"
         ctrl="0 -0.785398163 0 -2.35619449 0 1.57079633 0.785398163 0.085"/>
  </keyframe>
</mujoco>
