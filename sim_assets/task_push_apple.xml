<!--
  Task (b) "push an apple onto a white-paper region".
  * apple: free sphere r 0.04 m, 150 g, with rolling friction (condim 6) so
    that a push ends with the apple at rest instead of rolling off.
  * paper: a white A5-like sheet 0.15 x 0.21 m as a mocap body (moved by
    reset) with a visual-only 1 mm box (contype 0): success is decided by
    the apple centre lying over it.
  Keyframe `ready`: the base scene's, padded with the apple's default pose.
-->
<mujoco model="task_push_apple">
  <include file="scene.xml"/>

  <worldbody>
    <body name="apple" pos="0.45 -0.15 0.04">
      <freejoint name="apple_free"/>
      <geom name="apple" type="sphere" size="0.04" mass="0.15" rgba="0.8 0.08 0.06 1"
            condim="6" friction="0.9 0.01 0.003"/>
      <geom name="apple_stem" type="capsule" fromto="0 0 0.036 0.003 0 0.05" size="0.0025"
            contype="0" conaffinity="0" density="0" rgba="0.35 0.22 0.1 1"/>
    </body>

    <body name="paper_region" mocap="true" pos="0.5 0.1 0">
      <geom name="paper_region" type="box" size="0.075 0.105 0.0005" pos="0 0 0.0005"
            contype="0" conaffinity="0" density="0" rgba="0.97 0.97 0.97 1"/>
    </body>
  </worldbody>
</mujoco>
