<!--
  Task (a) "place a yellow duck into a paper box".
  * duck: free compound body of spheres and capsules (body r 0.032 m, head
    r 0.02 m, beak capsule), a thin flat box under the body so it stands,
    45 g in all. Graspable across the body (0.064 m) or the head (0.04 m).
  * box: open paper box as a mocap body (static in the dynamics, moved by
    reset): inner 0.14 x 0.14 m, walls 0.07 m high and 4 mm thick.
  Keyframe `ready` is the base scene's, padded with the duck's default pose
  (nq = 9 + 7 = 16). Only primitive collision geoms (MJX).
-->
<mujoco model="task_duck_box">
  <include file="scene.xml"/>
  <!-- Soft friction lets a held object creep slowly in the grasp; the
       noslip pass removes it. C MuJoCo only: MJX ignores noslip. -->
  <option noslip_iterations="4"/>

  <default>
    <default class="duck">
      <geom rgba="0.98 0.84 0.1 1" friction="1.0 0.01 0.001" density="0"/>
    </default>
    <default class="paperbox">
      <geom type="box" rgba="0.93 0.9 0.82 1" friction="0.7 0.01 0.001" density="300"/>
    </default>
  </default>

  <worldbody>
    <body name="duck" pos="0.45 -0.15 0.0">
      <freejoint name="duck_free"/>
      <geom name="duck_body" class="duck" type="sphere" size="0.032" pos="0 0 0.036" mass="0.03"/>
      <geom name="duck_base" class="duck" type="box" size="0.02 0.018 0.003" pos="0 0 0.003" mass="0.004"/>
      <geom name="duck_tail" class="duck" type="capsule" fromto="-0.025 0 0.045 -0.042 0 0.058" size="0.008"
            mass="0.002"/>
      <geom name="duck_head" class="duck" type="sphere" size="0.02" pos="0.02 0 0.082" mass="0.008"/>
      <geom name="duck_beak" class="duck" type="capsule" fromto="0.036 0 0.078 0.05 0 0.076" size="0.006"
            mass="0.001" rgba="0.95 0.45 0.05 1"/>
      <geom name="duck_eye_l" type="sphere" size="0.003" pos="0.033 0.011 0.088" contype="0" conaffinity="0"
            density="0" rgba="0.05 0.05 0.05 1"/>
      <geom name="duck_eye_r" type="sphere" size="0.003" pos="0.033 -0.011 0.088" contype="0" conaffinity="0"
            density="0" rgba="0.05 0.05 0.05 1"/>
    </body>

    <body name="paper_box" mocap="true" pos="0.45 0.15 0">
      <geom name="box_floor" class="paperbox" size="0.074 0.074 0.002" pos="0 0 0.002"/>
      <geom name="box_wall_px" class="paperbox" size="0.004 0.074 0.035" pos="0.074 0 0.035"/>
      <geom name="box_wall_nx" class="paperbox" size="0.004 0.074 0.035" pos="-0.074 0 0.035"/>
      <geom name="box_wall_py" class="paperbox" size="0.078 0.004 0.035" pos="0 0.074 0.035"/>
      <geom name="box_wall_ny" class="paperbox" size="0.078 0.004 0.035" pos="0 -0.074 0.035"/>
      <site name="box_inner" type="box" size="0.07 0.07 0.035" pos="0 0 0.039" rgba="0 1 0 0.1" group="4"/>
    </body>
  </worldbody>
</mujoco>
