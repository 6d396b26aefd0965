<!--
  Task (d) "pour water from a mineral-water bottle into an empty bottle".
  * source bottle `bottle_src`: free body, open top, a floor and four box
    walls; outer 0.064 x 0.064 m, inner 0.052 x 0.052 m, 0.11 m high, 70 g.
    Graspable across its 0.064 m width.
  * target bottle `bottle_dst`: mocap body (static in the dynamics, moved by
    reset), outer 0.086 x 0.086 m, inner 0.07 x 0.07 m, 0.09 m high.
  * water: 30 free spheres r 0.006 m (0.9 g each, low friction, priority 2
    so that their own friction applies), started as a square pyramid of
    4x4 + 3x3 + 2x2 + 1 spheres (pitch 12.5 mm; tasks.water_layout) inside
    the source (bodies water00..water29). Success: >= 50 % of the sphere
    centres inside the target's inner volume (site `dst_inner`).
  Sites `src_inner` / `dst_inner` (boxes, group 4) are the inner volumes.
  Keyframe `ready`: the base scene's, padded with the default poses of the
  source and the spheres (nq = 9 + 7 + 30 * 7 = 226). Only boxes and
  spheres collide (MJX).
-->
<mujoco model="task_pour">
  <include file="scene.xml"/>
  <!-- Soft friction lets a held object creep slowly in the grasp; the
       noslip pass removes it. C MuJoCo only: MJX ignores noslip. -->
  <option noslip_iterations="4"/>

  <default>
    <default class="bottle">
      <geom type="box" rgba="0.55 0.75 0.9 0.35" friction="0.9 0.01 0.001" density="0"/>
    </default>
    <default class="water">
      <geom type="sphere" size="0.006" mass="0.0009" rgba="0.15 0.45 0.95 1" friction="0.3 0.005 0.0001" priority="2"
            solref="0.004 1"/>
    </default>
  </default>

  <worldbody>
    <body name="bottle_src" pos="0.45 -0.15 0">
      <freejoint name="bottle_src_free"/>
      <geom name="src_floor" class="bottle" size="0.032 0.032 0.003" pos="0 0 0.003" mass="0.014"
            rgba="0.55 0.75 0.9 0.6"/>
      <geom name="src_wall_px" class="bottle" size="0.003 0.032 0.055" pos="0.029 0 0.055" mass="0.014"/>
      <geom name="src_wall_nx" class="bottle" size="0.003 0.032 0.055" pos="-0.029 0 0.055" mass="0.014"/>
      <geom name="src_wall_py" class="bottle" size="0.026 0.003 0.055" pos="0 0.029 0.055" mass="0.014"/>
      <geom name="src_wall_ny" class="bottle" size="0.026 0.003 0.055" pos="0 -0.029 0.055" mass="0.014"/>
      <geom name="src_label" type="box" size="0.0325 0.0325 0.02" pos="0 0 0.06" contype="0" conaffinity="0"
            density="0" rgba="0.1 0.35 0.8 0.5"/>
      <site name="src_inner" type="box" size="0.026 0.026 0.052" pos="0 0 0.058" rgba="0 1 0 0.1" group="4"/>
      <site name="src_mouth" pos="0 0 0.11" size="0.004" group="4"/>
    </body>

    <body name="bottle_dst" mocap="true" pos="0.5 0.15 0">
      <geom name="dst_floor" class="bottle" size="0.043 0.043 0.003" pos="0 0 0.003" rgba="0.6 0.85 0.6 0.6"/>
      <geom name="dst_wall_px" class="bottle" size="0.004 0.043 0.045" pos="0.039 0 0.045"
            rgba="0.6 0.85 0.6 0.35"/>
      <geom name="dst_wall_nx" class="bottle" size="0.004 0.043 0.045" pos="-0.039 0 0.045"
            rgba="0.6 0.85 0.6 0.35"/>
      <geom name="dst_wall_py" class="bottle" size="0.035 0.004 0.045" pos="0 0.039 0.045"
            rgba="0.6 0.85 0.6 0.35"/>
      <geom name="dst_wall_ny" class="bottle" size="0.035 0.004 0.045" pos="0 -0.039 0.045"
            rgba="0.6 0.85 0.6 0.35"/>
      <site name="dst_inner" type="box" size="0.035 0.035 0.042" pos="0 0 0.048" rgba="0 1 0 0.1" group="4"/>
      <site name="dst_mouth" pos="0 0 0.09" size="0.004" group="4"/>
    </body>

    <body name="water00" pos="0.43125 -0.16875 0.0125"><freejoint name="water00_free"/><geom name="water00" class="water"/></body>
    <body name="water01" pos="0.43125 -0.15625 0.0125"><freejoint name="water01_free"/><geom name="water01" class="water"/></body>
    <body name="water02" pos="0.43125 -0.14375 0.0125"><freejoint name="water02_free"/><geom name="water02" class="water"/></body>
    <body name="water03" pos="0.43125 -0.13125 0.0125"><freejoint name="water03_free"/><geom name="water03" class="water"/></body>
    <body name="water04" pos="0.44375 -0.16875 0.0125"><freejoint name="water04_free"/><geom name="water04" class="water"/></body>
    <body name="water05" pos="0.44375 -0.15625 0.0125"><freejoint name="water05_free"/><geom name="water05" class="water"/></body>
    <body name="water06" pos="0.44375 -0.14375 0.0125"><freejoint name="water06_free"/><geom name="water06" class="water"/></body>
    <body name="water07" pos="0.44375 -0.13125 0.0125"><freejoint name="water07_free"/><geom name="water07" class="water"/></body>
    <body name="water08" pos="0.45625 -0.16875 0.0125"><freejoint name="water08_free"/><geom name="water08" class="water"/></body>
    <body name="water09" pos="0.45625 -0.15625 0.0125"><freejoint name="water09_free"/><geom name="water09" class="water"/></body>
    <body name="water10" pos="0.45625 -0.14375 0.0125"><freejoint name="water10_free"/><geom name="water10" class="water"/></body>
    <body name="water11" pos="0.45625 -0.13125 0.0125"><freejoint name="water11_free"/><geom name="water11" class="water"/></body>
    <body name="water12" pos="0.46875 -0.16875 0.0125"><freejoint name="water12_free"/><geom name="water12" class="water"/></body>
    <body name="water13" pos="0.46875 -0.15625 0.0125"><freejoint name="water13_free"/><geom name="water13" class="water"/></body>
    <body name="water14" pos="0.46875 -0.14375 0.0125"><freejoint name="water14_free"/><geom name="water14" class="water"/></body>
    <body name="water15" pos="0.46875 -0.13125 0.0125"><freejoint name="water15_free"/><geom name="water15" class="water"/></body>
    <body name="water16" pos="0.43750 -0.16250 0.0209"><freejoint name="water16_free"/><geom name="water16" class="water"/></body>
    <body name="water17" pos="0.43750 -0.15000 0.0209"><freejoint name="water17_free"/><geom name="water17" class="water"/></body>
    <body name="water18" pos="0.43750 -0.13750 0.0209"><freejoint name="water18_free"/><geom name="water18" class="water"/></body>
    <body name="water19" pos="0.45000 -0.16250 0.0209"><freejoint name="water19_free"/><geom name="water19" class="water"/></body>
    <body name="water20" pos="0.45000 -0.15000 0.0209"><freejoint name="water20_free"/><geom name="water20" class="water"/></body>
    <body name="water21" pos="0.45000 -0.13750 0.0209"><freejoint name="water21_free"/><geom name="water21" class="water"/></body>
    <body name="water22" pos="0.46250 -0.16250 0.0209"><freejoint name="water22_free"/><geom name="water22" class="water"/></body>
    <body name="water23" pos="0.46250 -0.15000 0.0209"><freejoint name="water23_free"/><geom name="water23" class="water"/></body>
    <body name="water24" pos="0.46250 -0.13750 0.0209"><freejoint name="water24_free"/><geom name="water24" class="water"/></body>
    <body name="water25" pos="0.44375 -0.15625 0.0293"><freejoint name="water25_free"/><geom name="water25" class="water"/></body>
    <body name="water26" pos="0.44375 -0.14375 0.0293"><freejoint name="water26_free"/><geom name="water26" class="water"/></body>
    <body name="water27" pos="0.45625 -0.15625 0.0293"><freejoint name="water27_free"/><geom name="water27" class="water"/></body>
    <body name="water28" pos="0.45625 -0.14375 0.0293"><freejoint name="water28_free"/><geom name="water28" class="water"/></body>
    <body name="water29" pos="0.45000 -0.15000 0.0377"><freejoint name="water29_free"/><geom name="water29" class="water"/></body>
  </worldbody>
</mujoco>
