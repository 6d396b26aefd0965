<!--
  Off-task trajectory scene (paper: "grasping bread and placing it in a
  basket", the trajectory tau_0 that initializes B0).
  * bread: free box 0.12 x 0.06 x 0.05 m, 80 g, grasped across its 0.06 m side.
  * basket: mocap body (static in the dynamics, moved by reset through
    data.mocap_pos/quat), a floor and four box walls; inner 0.20 x 0.15 m,
    walls 0.06 m high. Only primitive collision geoms (MJX).
  The base scene's keyframe `ready` is kept: MuJoCo pads its qpos with the
  bread's default pose, so nq = 7 arm + 2 fingers + 7 bread = 16.
-->
<mujoco model="task_bread_basket">
  <include file="scene.xml"/>
  <!-- Soft friction lets a held object creep slowly in the grasp; the
       noslip pass removes it. C MuJoCo only: MJX ignores noslip. -->
  <option noslip_iterations="4"/>

  <default>
    <default class="basket">
      <geom type="box" rgba="0.62 0.42 0.22 1" friction="0.8 0.01 0.001" density="400"/>
    </default>
  </default>

  <worldbody>
    <body name="bread" pos="0.45 -0.15 0.026">
      <freejoint name="bread_free"/>
      <geom name="bread" type="box" size="0.06 0.03 0.025" mass="0.08" rgba="0.85 0.62 0.32 1"
            friction="1.0 0.01 0.001"/>
      <geom name="bread_crust" type="capsule" fromto="-0.05 0 0.024 0.05 0 0.024" size="0.022"
            contype="0" conaffinity="0" density="0" rgba="0.72 0.45 0.2 1"/>
    </body>

    <body name="basket" mocap="true" pos="0.45 0.15 0">
      <geom name="basket_floor" class="basket" size="0.106 0.081 0.003" pos="0 0 0.003"/>
      <geom name="basket_wall_px" class="basket" size="0.006 0.081 0.03" pos="0.106 0 0.03"/>
      <geom name="basket_wall_nx" class="basket" size="0.006 0.081 0.03" pos="-0.106 0 0.03"/>
      <geom name="basket_wall_py" class="basket" size="0.112 0.006 0.03" pos="0 0.081 0.03"/>
      <geom name="basket_wall_ny" class="basket" size="0.112 0.006 0.03" pos="0 -0.081 0.03"/>
      <site name="basket_inner" type="box" size="0.1 0.075 0.03" pos="0 0 0.036" rgba="0 1 0 0.1" group="4"/>
    </body>
  </worldbody>
</mujoco>
