<!--
  Franka Research 3 arm + Robotiq-2F-85-like parallel gripper + wrist camera.
  Written by knowbody-jax from public facts (see ../shared/FACTS.md):

  * Kinematics: Franka's published Craig (modified) DH table. Body `linkI` is
    DH frame I. Craig's T_{I-1,I} = RotX(alpha_{I-1}) TransX(a_{I-1})
    RotZ(q_I) TransZ(d_I) = TransX(a) RotX(alpha) TransZ(d) RotZ(q), so each
    body has pos = (a, 0, 0) + RotX(alpha) (0, 0, d), quat = RotX(alpha), and
    a hinge about its local z through its origin.
      I  a_{I-1}   d_I    alpha_{I-1}  -> pos                 quat (wxyz)
      1  0         0.333  0               (0 0 0.333)          1 0 0 0
      2  0         0      -pi/2           (0 0 0)              c -s 0 0
      3  0         0.316  pi/2            (0 -0.316 0)         c  s 0 0
      4  0.0825    0      pi/2            (0.0825 0 0)         c  s 0 0
      5  -0.0825   0.384  -pi/2           (-0.0825 0.384 0)    c -s 0 0
      6  0         0      pi/2            (0 0 0)              c  s 0 0
      7  0.088     0      pi/2            (0.088 0 0)          c  s 0 0
      flange (panda_link8): 0.107 along link7 z.      c = s = sqrt(1/2)
  * Limits: FR3 joint position limits (franka_description URDF) and velocity
    limits [2.62 2.62 2.62 2.62 5.26 4.18 5.26] rad/s (kept in the custom
    numeric `fr3_velocity_limits`; MuJoCo has no per-joint velocity limit).
  * Self-collision capsules `sc_*`: radius/length of Franka's own
    self-collision capsules (link1 0.06/0.283, link2 0.06/0.12, link3
    0.06/0.15, link4 0.06/0.12, link5 0.06/0.10 + 0.025/0.14, link6
    0.05/0.08, link7 0.04/0.14 + 0.03/0.01), placed by this project on each
    link's skeleton. They are contype/conaffinity 0: the arm is checked by the
    kinematic capsule model (knowbody_jax.kinematics), not by contact
    physics, which keeps MJX contact slots few. Only primitive geoms (MJX).
  * Gripper: 0-85 mm stroke. Fingertip centre 130 mm from the gripper base
    fully open, 144 mm closed (the 2F-85 four-bar swings the pads); modelled
    by slide joints tilted by atan(14/42.5) so that opening moves each pad
    42.5 mm out and 14 mm back. Coupling plate 6 mm. Declared TCP site `tcp`
    0.15 m from the flange (the closed fingertip centre); the true fingertip
    point depends on the opening (sites `left_tip`, `right_tip`).
  * Wrist camera `wrist`: ZED Mini-like, 16:9, fovy 60 deg (about 90 x 60),
    rigidly on the gripper, looking along the gripper axis tilted 4 deg in.
-->
<mujoco model="fr3">
  <compiler angle="radian" autolimits="true"/>

  <custom>
    <numeric name="fr3_velocity_limits" data="2.62 2.62 2.62 2.62 5.26 4.18 5.26"/>
    <!-- Capsule pairs of non-adjacent links that overlap by construction near
         the shoulder (link1 column vs upper arm), excluded from the
         self-collision model as Franka's own model does for close pairs. -->
    <text name="sc_exclude" data="sc_link1 sc_link3"/>
    <numeric name="fr3_ready_pose" data="0 -0.785398163 0 -2.35619449 0 1.57079633 0.785398163"/>
  </custom>

  <default>
    <default class="fr3">
      <joint type="hinge" axis="0 0 1" damping="10" armature="0.1" frictionloss="0"/>
      <position kp="2000" kv="200" forcerange="-87 87"/>
      <default class="fr3_wrist_act">
        <position kp="1000" kv="100" forcerange="-12 12"/>
      </default>
      <default class="sc">
        <geom type="capsule" contype="0" conaffinity="0" group="1" rgba="0.92 0.92 0.95 1"
              density="0"/>
      </default>
      <default class="grip_visual">
        <geom contype="0" conaffinity="0" group="1" rgba="0.15 0.15 0.17 1" density="0"/>
      </default>
      <default class="pad">
        <geom type="box" contype="1" conaffinity="1" group="1" rgba="0.25 0.25 0.28 1"
              friction="1.5 0.02 0.001" solref="0.004 1" solimp="0.95 0.99 0.001" condim="4"
              priority="1" mass="0.02"/>
      </default>
      <default class="finger">
        <joint type="slide" damping="20" armature="0.01" range="0 0.044747"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="link0" childclass="fr3">
      <inertial pos="-0.04 0 0.06" mass="2.9" diaginertia="0.012 0.012 0.012"/>
      <geom name="sc_link0" class="sc" fromto="-0.04 0 0.03 -0.04 0 0.14" size="0.08"/>
      <body name="link1" gravcomp="1" pos="0 0 0.333">
        <inertial pos="0 -0.03 -0.13" mass="2.74" diaginertia="0.018 0.018 0.005"/>
        <joint name="joint1" range="-2.7437 2.7437"/>
        <geom name="sc_link1" class="sc" fromto="0 0 -0.233 0 0 0.05" size="0.06"/>
        <body name="link2" gravcomp="1" quat="0.7071067811865476 -0.7071067811865476 0 0">
          <inertial pos="0 -0.07 0.03" mass="2.74" diaginertia="0.018 0.005 0.018"/>
          <joint name="joint2" range="-1.7837 1.7837"/>
          <geom name="sc_link2" class="sc" fromto="0 0 -0.06 0 0 0.06" size="0.06"/>
          <body name="link3" gravcomp="1" pos="0 -0.316 0" quat="0.7071067811865476 0.7071067811865476 0 0">
            <inertial pos="0.04 0.02 -0.07" mass="2.38" diaginertia="0.012 0.012 0.005"/>
            <joint name="joint3" range="-2.9007 2.9007"/>
            <geom name="sc_link3" class="sc" fromto="0 0 -0.21 0 0 -0.06" size="0.06"/>
            <body name="link4" gravcomp="1" pos="0.0825 0 0" quat="0.7071067811865476 0.7071067811865476 0 0">
              <inertial pos="-0.05 0.07 0.03" mass="2.38" diaginertia="0.012 0.005 0.012"/>
              <joint name="joint4" range="-3.0421 -0.1518"/>
              <geom name="sc_link4" class="sc" fromto="0 0 -0.06 0 0 0.06" size="0.06"/>
              <body name="link5" gravcomp="1" pos="-0.0825 0.384 0" quat="0.7071067811865476 -0.7071067811865476 0 0">
                <inertial pos="0 0.04 -0.15" mass="2.74" diaginertia="0.022 0.02 0.005"/>
                <joint name="joint5" range="-2.8065 2.8065"/>
                <geom name="sc_link5_a" class="sc" fromto="0 0 -0.31 0 0 -0.21" size="0.06"/>
                <geom name="sc_link5_b" class="sc" fromto="0 0.08 -0.20 0 0.08 -0.06" size="0.025"/>
                <body name="link6" gravcomp="1" quat="0.7071067811865476 0.7071067811865476 0 0">
                  <inertial pos="0.06 -0.01 0.01" mass="1.55" diaginertia="0.004 0.004 0.004"/>
                  <joint name="joint6" range="0.5445 4.5169"/>
                  <geom name="sc_link6" class="sc" fromto="0 0 -0.04 0 0 0.04" size="0.05"/>
                  <body name="link7" gravcomp="1" pos="0.088 0 0" quat="0.7071067811865476 0.7071067811865476 0 0">
                    <inertial pos="0.01 0.01 0.08" mass="0.54" diaginertia="0.001 0.001 0.001"/>
                    <joint name="joint7" range="-3.0159 3.0159"/>
                    <geom name="sc_link7_a" class="sc" fromto="0 0 -0.04 0 0 0.10" size="0.04"/>
                    <geom name="sc_link7_b" class="sc" fromto="0.042 0.042 0.075 0.042 0.042 0.085" size="0.03"/>
                    <site name="flange" pos="0 0 0.107" size="0.005" rgba="1 0 0 1" group="4"/>
                    <!-- Gripper base: coupling plate 6 mm, rotated -45 deg about the
                         flange z like Franka's own hand, so that at the ready pose
                         the fingers open along the base y axis. -->
                    <body name="gripper" gravcomp="1" pos="0 0 0.113" quat="0.9238795325112867 0 0 -0.3826834323650898">
                      <inertial pos="0 0 0.05" mass="0.9" diaginertia="0.0025 0.0025 0.0015"/>
                      <geom name="sc_palm" class="sc" fromto="0 0 0.015 0 0 0.075" size="0.045"
                            rgba="0.15 0.15 0.17 1"/>
                      <geom name="coupling" class="grip_visual" type="box" size="0.035 0.035 0.003"
                            pos="0 0 -0.003"/>
                      <geom name="knuckles" class="grip_visual" type="box" size="0.015 0.045 0.012"
                            pos="0 0 0.09"/>
                      <site name="tcp" pos="0 0 0.144" size="0.006" rgba="0 1 0 1" group="4"/>
                      <camera name="wrist" pos="0 -0.085 0.035" fovy="60"
                              xyaxes="1 0 0 0 -0.997564050 0.069756474"/>
                      <geom name="wrist_cam_body" class="grip_visual" type="box" size="0.045 0.012 0.012"
                            pos="0 -0.085 0.023" rgba="0.1 0.1 0.1 1"/>
                      <!-- Left finger: opens toward +y. Slide axis tilted so that
                           0.044747 m of travel = 42.5 mm out, 14 mm back. -->
                      <body name="left_finger" gravcomp="1" pos="0 0.0 0.0">
                        <inertial pos="0 0.01 0.12" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
                        <joint name="finger_left" class="finger" axis="0 0.949781 -0.312872"/>
                        <geom name="sc_finger_left" class="sc" fromto="0 0.012 0.095 0 0.012 0.138" size="0.012"
                              rgba="0.2 0.2 0.22 1"/>
                        <geom name="pad_left" class="pad" size="0.011 0.004 0.011" pos="0 0.004 0.133"/>
                        <site name="left_tip" pos="0 0 0.144" size="0.003" rgba="0 0 1 1" group="4"/>
                      </body>
                      <body name="right_finger" gravcomp="1" pos="0 0.0 0.0">
                        <inertial pos="0 -0.01 0.12" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
                        <joint name="finger_right" class="finger" axis="0 -0.949781 -0.312872"/>
                        <geom name="sc_finger_right" class="sc" fromto="0 -0.012 0.095 0 -0.012 0.138" size="0.012"
                              rgba="0.2 0.2 0.22 1"/>
                        <geom name="pad_right" class="pad" size="0.011 0.004 0.011" pos="0 -0.004 0.133"/>
                        <site name="right_tip" pos="0 0 0.144" size="0.003" rgba="0 0 1 1" group="4"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="left_finger" body2="right_finger"/>
  </contact>

  <tendon>
    <!-- Opening (m) = lateral travel of both pads: coef = cos(tilt). -->
    <fixed name="opening">
      <joint joint="finger_left" coef="0.949781"/>
      <joint joint="finger_right" coef="0.949781"/>
    </fixed>
  </tendon>

  <equality>
    <joint joint1="finger_left" joint2="finger_right" polycoef="0 1 0 0 0" solref="0.005 1"/>
  </equality>

  <actuator>
    <position class="fr3" name="act1" joint="joint1" ctrlrange="-2.7437 2.7437"/>
    <position class="fr3" name="act2" joint="joint2" ctrlrange="-1.7837 1.7837"/>
    <position class="fr3" name="act3" joint="joint3" ctrlrange="-2.9007 2.9007"/>
    <position class="fr3" name="act4" joint="joint4" ctrlrange="-3.0421 -0.1518"/>
    <position class="fr3_wrist_act" name="act5" joint="joint5" ctrlrange="-2.8065 2.8065"/>
    <position class="fr3_wrist_act" name="act6" joint="joint6" ctrlrange="0.5445 4.5169"/>
    <position class="fr3_wrist_act" name="act7" joint="joint7" ctrlrange="-3.0159 3.0159"/>
    <!-- ctrl = commanded opening in metres, 0 (closed) .. 0.085 (open). -->
    <position name="gripper" tendon="opening" ctrlrange="0 0.085" kp="400" kv="20" forcerange="-140 140"/>
  </actuator>
</mujoco>
