<!--
  KUKA LBR iiwa 14 R820-like 7-DOF arm, written for torchcbf from published
  numbers (sources and every choice in docs/arm_models.md). No meshes.

  Structure: the link frames of the community iiwa descriptions (iiwa_stack's
  iiwa14 xacro): every link frame has its joint about local z and lies on the
  arm's axis at q = 0 (the arm then points straight up). The distances are
  KUKA's datasheet dimensions: 0.36 m base to A2, 0.42 m A2 to A4, 0.40 m A4
  to A6, 0.126 m A6 to the flange (split 0.1575 + 0.2025, 0.2045 + 0.2155,
  0.1845 + 0.2155, 0.081 + 0.045 between the link frames). The inertial
  parameters are the commonly used ones of the same description, verbatim
  (centre of mass and principal inertias in the link frames).

  Modelling choices (not published values):
  * armature="0.1" on every joint (reflected rotor inertia stand-in, as for the
    Panda), no damping, no friction: the dynamics are rigid body + armature.
  * One capsule per link (group 3, "collision"), sized to the arm's housings by
    eye; contacts are disabled, the capsules are for point placement.
  * Torque motors, gear 1, ctrlrange = +/- (320, 320, 176, 176, 110, 40, 40) N m.
  * Joint ranges from the datasheet: +/- 170, 120, 170, 120, 170, 120, 175 deg.
-->
<mujoco model="iiwa14">
  <compiler angle="degree" autolimits="true" inertiafromgeom="false"/>
  <option timestep="0.001" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>

  <default>
    <joint type="hinge" axis="0 0 1" armature="0.1" damping="0" frictionloss="0"/>
    <geom type="capsule" contype="1" conaffinity="1" group="3" rgba="1 0.45 0 1"/>
    <motor ctrllimited="true" gear="1"/>
  </default>

  <worldbody>
    <geom name="base_col" size="0.09" fromto="0 0 0 0 0 0.1"/>
    <body name="link1" pos="0 0 0.1575">
      <inertial pos="0 -0.03 0.12" mass="4" diaginertia="0.1 0.09 0.02"/>
      <joint name="a1" range="-170 170"/>
      <geom name="link1_col" size="0.08" fromto="0 0 0 0 0 0.2025"/>
      <body name="link2" pos="0 0 0.2025" quat="0 0 1 1">
        <inertial pos="0.0003 0.059 0.042" mass="4" diaginertia="0.05 0.018 0.044"/>
        <joint name="a2" range="-120 120"/>
        <geom name="link2_col" size="0.08" fromto="0 0 0 0 0.2045 0"/>
        <body name="link3" pos="0 0.2045 0" quat="0 0 1 1">
          <inertial pos="0 0.03 0.13" mass="3" diaginertia="0.08 0.075 0.01"/>
          <joint name="a3" range="-170 170"/>
          <geom name="link3_col" size="0.07" fromto="0 0 0 0 0 0.2155"/>
          <body name="link4" pos="0 0 0.2155" quat="1 1 0 0">
            <inertial pos="0 0.067 0.034" mass="2.7" diaginertia="0.03 0.01 0.029"/>
            <joint name="a4" range="-120 120"/>
            <geom name="link4_col" size="0.07" fromto="0 0 0 0 0.1845 0"/>
            <body name="link5" pos="0 0.1845 0" quat="0 0 1 1">
              <inertial pos="0.0001 0.021 0.076" mass="1.7"
                        diaginertia="0.02 0.018 0.005"/>
              <joint name="a5" range="-170 170"/>
              <geom name="link5_col" size="0.065" fromto="0 0 0 0 0 0.2155"/>
              <body name="link6" pos="0 0 0.2155" quat="1 1 0 0">
                <inertial pos="0 0.0006 0.0004" mass="1.8"
                          diaginertia="0.005 0.0036 0.0047"/>
                <joint name="a6" range="-120 120"/>
                <geom name="link6_col" size="0.06" fromto="0 0 0 0 0.081 0"/>
                <body name="link7" pos="0 0.081 0" quat="0 0 1 1">
                  <inertial pos="0 0 0.02" mass="0.3" diaginertia="0.001 0.001 0.001"/>
                  <joint name="a7" range="-175 175"/>
                  <geom name="link7_col" size="0.05" fromto="0 0 0 0 0 0.045"/>
                  <site name="flange" pos="0 0 0.045" size="0.005" rgba="1 0 0 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="a1" joint="a1" ctrlrange="-320 320"/>
    <motor name="a2" joint="a2" ctrlrange="-320 320"/>
    <motor name="a3" joint="a3" ctrlrange="-176 176"/>
    <motor name="a4" joint="a4" ctrlrange="-176 176"/>
    <motor name="a5" joint="a5" ctrlrange="-110 110"/>
    <motor name="a6" joint="a6" ctrlrange="-40 40"/>
    <motor name="a7" joint="a7" ctrlrange="-40 40"/>
  </actuator>
  <!-- A bent pose well inside the limits: [0, 30, 0, -90, 0, 60, 0] deg. -->
  <keyframe>
    <key name="home" qpos="0 0.5235987755982988 0 -1.5707963267948966 0 1.0471975511965976 0"/>
  </keyframe>
</mujoco>
