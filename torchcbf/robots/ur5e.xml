<!--
  UR5e-like 6-DOF arm, written for torchcbf from published numbers (sources and
  every choice in docs/arm_models.md). No meshes.

  Structure: Universal Robots' standard Denavit-Hartenberg parameters, written
  body by body. Body <link> carries joint i (a hinge about its local z axis, as
  in DH: joint i turns about z_{i-1}); its jointless child <link>_frame is DH
  frame i, placed by the fixed part of the DH transform, Tz(d_i) Tx(a_i)
  Rx(alpha_i). The inertial parameters Universal Robots publish are given in
  the DH frames, so they sit on the _frame bodies verbatim (mass, centre of
  mass, inertia about the centre of mass in frame-i axes); the torch dynamics
  lump each _frame body onto its link.

    i   d [m]     a [m]     alpha
    1   0.1625    0         pi/2
    2   0         -0.425    0
    3   0         -0.3922   0
    4   0.1333    0         pi/2
    5   0.0997    0         -pi/2
    6   0.0996    0         0

  Modelling choices (not published values):
  * armature="0.1" on every joint (reflected rotor inertia stand-in, as for the
    Panda), no damping, no friction: the dynamics are rigid body + armature.
  * One capsule per link (group 3, "collision"), sized to the arm's housings by
    eye; contacts are disabled, the capsules are for point placement.
  * Torque motors, gear 1, ctrlrange = +/- (150, 150, 150, 28, 28, 28) N m.
  * Joint ranges +/- 360 deg, the elbow +/- 180 deg.
-->
<mujoco model="ur5e">
  <compiler angle="degree" autolimits="true" inertiafromgeom="false"/>
  <option timestep="0.001" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>

  <default>
    <joint type="hinge" axis="0 0 1" armature="0.1" damping="0" frictionloss="0"/>
    <geom type="capsule" contype="1" conaffinity="1" group="3" rgba="0.6 0.7 0.9 1"/>
    <motor ctrllimited="true" gear="1"/>
  </default>

  <worldbody>
    <geom name="base_col" size="0.075" fromto="0 0 0 0 0 0.05"/>
    <body name="shoulder">
      <joint name="shoulder_pan" range="-360 360"/>
      <geom name="shoulder_col" size="0.06" fromto="0 0 0.03 0 0 0.1625"/>
      <body name="shoulder_frame" pos="0 0 0.1625" quat="1 1 0 0">
        <inertial pos="0 -0.02561 0.00193" mass="3.761"
                  fullinertia="0.0084 0.0064 0.0084 0 0 0"/>
        <body name="upper_arm">
          <joint name="shoulder_lift" range="-360 360"/>
          <geom name="upper_arm_col" size="0.06" fromto="0 0 0.138 -0.425 0 0.138"/>
          <body name="upper_arm_frame" pos="-0.425 0 0">
            <inertial pos="0.2125 0 0.11336" mass="8.058"
                      fullinertia="0.0078 0.21 0.21 0 0 0"/>
            <body name="forearm">
              <joint name="elbow" range="-180 180"/>
              <geom name="forearm_col" size="0.05" fromto="0 0 0.007 -0.3922 0 0.007"/>
              <body name="forearm_frame" pos="-0.3922 0 0">
                <inertial pos="0.15 0 0.0265" mass="2.846"
                          fullinertia="0.0016 0.0462 0.0462 0 0 0"/>
                <body name="wrist1">
                  <joint name="wrist_1" range="-360 360"/>
                  <geom name="wrist1_col" size="0.045" fromto="0 0 0.06 0 0 0.1333"/>
                  <body name="wrist1_frame" pos="0 0 0.1333" quat="1 1 0 0">
                    <inertial pos="0 -0.0018 0.01634" mass="1.37"
                              fullinertia="0.0016 0.0016 0.0009 0 0 0"/>
                    <body name="wrist2">
                      <joint name="wrist_2" range="-360 360"/>
                      <geom name="wrist2_col" size="0.045" fromto="0 0 0 0 0 0.0997"/>
                      <body name="wrist2_frame" pos="0 0 0.0997" quat="1 -1 0 0">
                        <inertial pos="0 0.0018 0.01634" mass="1.3"
                                  fullinertia="0.0016 0.0016 0.0009 0 0 0"/>
                        <body name="wrist3">
                          <joint name="wrist_3" range="-360 360"/>
                          <geom name="wrist3_col" size="0.045" fromto="0 0 0 0 0 0.0996"/>
                          <body name="wrist3_frame" pos="0 0 0.0996">
                            <inertial pos="0 0 -0.001159" mass="0.365"
                                      fullinertia="0.0001 0.0001 0.0001 0 0 0"/>
                            <site name="flange" size="0.005" rgba="1 0 0 1"/>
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
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="shoulder_pan" joint="shoulder_pan" ctrlrange="-150 150"/>
    <motor name="shoulder_lift" joint="shoulder_lift" ctrlrange="-150 150"/>
    <motor name="elbow" joint="elbow" ctrlrange="-150 150"/>
    <motor name="wrist_1" joint="wrist_1" ctrlrange="-28 28"/>
    <motor name="wrist_2" joint="wrist_2" ctrlrange="-28 28"/>
    <motor name="wrist_3" joint="wrist_3" ctrlrange="-28 28"/>
  </actuator>
  <!-- UR's usual home pose: arm up, wrist bent, [0, -90, 90, -90, -90, 0] deg. -->
  <keyframe>
    <key name="home" qpos="0 -1.5707963267948966 1.5707963267948966 -1.5707963267948966 -1.5707963267948966 0"/>
  </keyframe>
</mujoco>
