<!--
  knowbody-jax base scene: FR3 + gripper on a table, two third-person cameras
  (`left`, `right`: ZED 2i-like, fovy 70 deg) and static visual landmarks for
  the wrist camera (textured table + coloured patches and beads that OpenCV
  can track; visual only, so they add no contact slots in MJX).
  World frame = robot base frame (link0 at the origin); the table top is z = 0.
  Task scenes include this file and add their objects.
-->
<mujoco model="knowbody_scene">
  <include file="fr3.xml"/>

  <option timestep="0.002" integrator="implicitfast" cone="pyramidal" solver="Newton"
          iterations="20" ls_iterations="10"/>

  <visual>
    <global offwidth="1280" offheight="720"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1"/>
  </visual>

  <asset>
    <texture name="table_tex" type="2d" builtin="checker" rgb1="0.78 0.72 0.62" rgb2="0.62 0.55 0.45"
             mark="random" random="0.08" markrgb="0.1 0.1 0.1" width="512" height="512"/>
    <material name="table_mat" texture="table_tex" texrepeat="6 6" reflectance="0"/>
    <texture name="floor_tex" type="2d" builtin="flat" rgb1="0.3 0.32 0.35" width="64" height="64"/>
    <material name="floor_mat" texture="floor_tex"/>
  </asset>

  <default>
    <default class="landmark">
      <geom contype="0" conaffinity="0" group="0" density="0"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0.4 0 2.0" dir="0 0 -1" directional="true" diffuse="0.5 0.5 0.5" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.05" pos="0 0 -0.75" material="floor_mat"/>
    <geom name="table" type="box" size="0.65 0.7 0.02" pos="0.45 0 -0.02" material="table_mat"
          friction="0.8 0.01 0.001"/>
    <camera name="left" pos="1.05 0.75 0.7" fovy="70"
            xyaxes="-0.755689 0.654931 0.000000 -0.317457 -0.366296 0.874671"/>
    <camera name="right" pos="1.05 -0.75 0.7" fovy="70"
            xyaxes="0.755689 0.654931 -0.000000 -0.317457 0.366296 0.874671"/>
    <geom name="landmark00" class="landmark" type="box" size="0.015 0.015 0.002" pos="0.570 0.302 0.002" euler="0 0 0.236" rgba="0.9 0.1 0.1 1"/>
    <geom name="landmark01" class="landmark" type="box" size="0.019 0.019 0.002" pos="0.654 -0.209 0.002" euler="0 0 0.596" rgba="0.1 0.7 0.2 1"/>
    <geom name="landmark02" class="landmark" type="sphere" size="0.014" pos="0.388 0.284 0.014" rgba="0.1 0.3 0.9 1"/>
    <geom name="landmark03" class="landmark" type="box" size="0.020 0.020 0.002" pos="0.223 0.244 0.002" euler="0 0 0.927" rgba="0.95 0.8 0.1 1"/>
    <geom name="landmark04" class="landmark" type="box" size="0.017 0.017 0.002" pos="0.666 -0.024 0.002" euler="0 0 1.002" rgba="0.8 0.2 0.8 1"/>
    <geom name="landmark05" class="landmark" type="sphere" size="0.014" pos="0.390 -0.168 0.014" rgba="0.1 0.8 0.8 1"/>
    <geom name="landmark06" class="landmark" type="box" size="0.017 0.017 0.002" pos="0.363 -0.042 0.002" euler="0 0 0.237" rgba="0.95 0.5 0.1 1"/>
    <geom name="landmark07" class="landmark" type="box" size="0.016 0.016 0.002" pos="0.503 0.041 0.002" euler="0 0 0.376" rgba="0.2 0.2 0.2 1"/>
    <geom name="landmark08" class="landmark" type="sphere" size="0.014" pos="0.777 0.222 0.014" rgba="0.9 0.1 0.1 1"/>
    <geom name="landmark09" class="landmark" type="box" size="0.015 0.015 0.002" pos="0.341 -0.258 0.002" euler="0 0 0.152" rgba="0.1 0.7 0.2 1"/>
    <geom name="landmark10" class="landmark" type="box" size="0.020 0.020 0.002" pos="0.563 -0.347 0.002" euler="0 0 0.338" rgba="0.1 0.3 0.9 1"/>
    <geom name="landmark11" class="landmark" type="sphere" size="0.014" pos="0.240 0.011 0.014" rgba="0.95 0.8 0.1 1"/>
    <geom name="landmark12" class="landmark" type="box" size="0.017 0.017 0.002" pos="0.481 0.317 0.002" euler="0 0 0.472" rgba="0.8 0.2 0.8 1"/>
    <geom name="landmark13" class="landmark" type="box" size="0.019 0.019 0.002" pos="0.572 0.011 0.002" euler="0 0 1.040" rgba="0.1 0.8 0.8 1"/>
    <geom name="landmark14" class="landmark" type="sphere" size="0.014" pos="0.498 -0.192 0.014" rgba="0.95 0.5 0.1 1"/>
    <geom name="landmark15" class="landmark" type="box" size="0.013 0.013 0.002" pos="0.227 -0.234 0.002" euler="0 0 1.327" rgba="0.2 0.2 0.2 1"/>
    <geom name="landmark16" class="landmark" type="box" size="0.020 0.020 0.002" pos="0.427 -0.377 0.002" euler="0 0 1.420" rgba="0.9 0.1 0.1 1"/>
    <geom name="landmark17" class="landmark" type="sphere" size="0.014" pos="0.578 0.184 0.014" rgba="0.1 0.7 0.2 1"/>
    <geom name="landmark18" class="landmark" type="box" size="0.017 0.017 0.002" pos="0.422 0.075 0.002" euler="0 0 0.228" rgba="0.1 0.3 0.9 1"/>
    <geom name="landmark19" class="landmark" type="box" size="0.014 0.014 0.002" pos="0.253 -0.085 0.002" euler="0 0 1.458" rgba="0.95 0.8 0.1 1"/>
  </worldbody>

  <keyframe>
    <key name="ready" qpos="0 -0.785398163 0 -2.35619449 0 1.57079633 0.785398163 0.0447 0.0447"
         ctrl="0 -0.785398163 0 -2.35619449 0 1.57079633 0.785398163 0.085"/>
  </keyframe>
</mujoco>
