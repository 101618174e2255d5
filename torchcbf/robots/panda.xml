<!--
  Franka Emika Panda, written for torchcbf from published numbers (sources in
  docs/panda_model.md: modified-DH kinematics, franka_description / Gaz et al. 2019
  inertials, Franka's joint and torque limits). No meshes; the small capsules
  are visual only (contype = conaffinity = 0, contacts disabled).

  Modelling choices:
  * link0 is the fixed base body (its inertial is listed but, being welded to
    the world, it does not enter the joint-space dynamics).
  * The hand and both fingers are jointless child bodies of link7 (fingers
    closed at hand + (0, 0, 0.0584)), i.e. lumped rigidly onto link7.
  * armature="0.1" on every arm joint follows MuJoCo Menagerie's Panda: it is
    a simulator choice, not an identified value, and it is what keeps a
    joint-torque PD stable at a 1 kHz Euler step (the bare wrist inertia is
    ~0.007 kg m^2). No joint damping and no friction: the dynamics are the
    rigid-body ones plus armature.
  * Torque motors, gear 1, ctrlrange = +/- tau_max.
-->
<mujoco model="panda">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>

  <default>
    <joint type="hinge" axis="0 0 1" limited="true" armature="0.1" damping="0"
           frictionloss="0"/>
    <geom type="capsule" contype="0" conaffinity="0" group="1" mass="0"
          rgba="0.9 0.9 0.9 1"/>
    <motor ctrllimited="true" gear="1"/>
  </default>

  <worldbody>
    <body name="link0">
      <inertial pos="-0.041018 -0.00014 0.049974" mass="0.629769"
                fullinertia="0.00315 0.00388 0.004285 8.29e-7 0.00015 8.23e-6"/>
      <geom size="0.06" fromto="0 0 0 0 0 0.14"/>
      <body name="link1" pos="0 0 0.333" quat="1 0 0 0">
        <inertial pos="0.003875 0.002081 -0.04762" mass="4.970684"
                  fullinertia="0.70337 0.70661 0.009117 -0.000139 0.006772 0.019169"/>
        <joint name="joint1" range="-2.8973 2.8973"/>
        <geom size="0.06" fromto="0 0 -0.19 0 0 0"/>
        <body name="link2" pos="0 0 0" quat="1 -1 0 0">
          <inertial pos="-0.003141 -0.02872 0.003495" mass="0.646926"
                    fullinertia="0.007962 0.02811 0.025995 -0.003925 0.010254 0.000704"/>
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom size="0.06" fromto="0 0 0 0 -0.19 0"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0">
            <inertial pos="0.027518 0.039252 -0.066502" mass="3.228604"
                      fullinertia="0.037242 0.036155 0.01083 -0.004761 -0.011396 -0.012805"/>
            <joint name="joint3" range="-2.8973 2.8973"/>
            <geom size="0.055" fromto="0 0 -0.12 0.0825 0 0"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0">
              <inertial pos="-0.05317 0.104419 0.027454" mass="3.587895"
                        fullinertia="0.025853 0.019552 0.028323 0.007796 -0.001332 0.008641"/>
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom size="0.055" fromto="0 0 0 -0.0825 0.12 0"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0">
                <inertial pos="-0.011953 0.041065 -0.038437" mass="1.225946"
                          fullinertia="0.035549 0.029474 0.008627 -0.002117 -0.004037 0.000229"/>
                <joint name="joint5" range="-2.8973 2.8973"/>
                <geom size="0.05" fromto="0 0 -0.26 0 0 0"/>
                <body name="link6" pos="0 0 0" quat="1 1 0 0">
                  <inertial pos="0.060149 -0.014117 -0.010517" mass="1.666555"
                            fullinertia="0.001964 0.004354 0.005433 0.000109 -0.001158 0.000341"/>
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom size="0.05" fromto="0 0 0 0.088 0 0"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0">
                    <inertial pos="0.010517 -0.004252 0.061597" mass="0.735522"
                              fullinertia="0.012516 0.010027 0.004815 -0.000428 -0.001196 -0.000741"/>
                    <joint name="joint7" range="-2.8973 2.8973"/>
                    <geom size="0.045" fromto="0 0 0 0 0 0.107"/>
                    <site name="flange" pos="0 0 0.107" size="0.005"/>
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">
                      <inertial pos="-0.01 0 0.03" mass="0.73"
                                diaginertia="0.001 0.0025 0.0017"/>
                      <geom size="0.03" fromto="0 -0.08 0.04 0 0.08 0.04"/>
                      <site name="tcp" pos="0 0 0.1034" size="0.005" rgba="1 0 0 1"/>
                      <body name="left_finger" pos="0 0 0.0584">
                        <inertial pos="0 0 0" mass="0.015"
                                  diaginertia="2.375e-6 2.375e-6 7.5e-7"/>
                        <geom size="0.01" fromto="0 0.01 0 0 0.01 0.04"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1">
                        <inertial pos="0 0 0" mass="0.015"
                                  diaginertia="2.375e-6 2.375e-6 7.5e-7"/>
                        <geom size="0.01" fromto="0 0.01 0 0 0.01 0.04"/>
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
    <motor name="joint1" joint="joint1" ctrlrange="-87 87"/>
    <motor name="joint2" joint="joint2" ctrlrange="-87 87"/>
    <motor name="joint3" joint="joint3" ctrlrange="-87 87"/>
    <motor name="joint4" joint="joint4" ctrlrange="-87 87"/>
    <motor name="joint5" joint="joint5" ctrlrange="-12 12"/>
    <motor name="joint6" joint="joint6" ctrlrange="-12 12"/>
    <motor name="joint7" joint="joint7" ctrlrange="-12 12"/>
  </actuator>
  <!-- The paper's initial configuration q(0) = [0, -pi/4, 0, -3pi/4, 0, 3pi/4, pi/4]. -->
  <keyframe>
    <key name="home" qpos="0 -0.785398163397 0 -2.35619449019 0 2.35619449019 0.785398163397"/>
  </keyframe>
</mujoco>
