<!-- A 4-DOF test arm written to exercise MJCF conventions the in-repo arms do
     not use: joint reference angles (ref), anchors off the body origin, axes
     that are not unit vectors, degrees with a zyx Euler sequence, every kind
     of frame orientation (quat, euler, xyaxes, zaxis, axisangle), bodies
     welded to the world and to a link, a full inertia matrix, default
     classes, and a site with its own rotation. Not a real robot. -->
<mujoco model="conventions_arm">
  <compiler angle="degree" eulerseq="zyx"/>
  <default>
    <joint armature="0.02"/>
    <geom type="capsule" size="0.04" contype="0" conaffinity="0"/>
    <default class="thin"><geom size="0.025"/></default>
  </default>
  <worldbody>
    <body name="base" pos="0.1 -0.2 0.3" euler="10 20 30">
      <geom type="cylinder" fromto="0 0 -0.05 0 0 0" size="0.06" mass="2"/>
      <body name="l1" pos="0 0 0.05" quat="0.9 0.1 0.3 0.2">
        <joint name="j1" axis="0 0 2" ref="25" range="-150 150" pos="0.01 0.02 0"/>
        <geom fromto="0 0 0 0 0 0.3" mass="1.5"/>
        <body name="l2" pos="0 0 0.3" xyaxes="0 1 0 -1 0 1">
          <joint name="j2" axis="1 1 0" ref="-40" range="-120 100" pos="0 0 0.02"/>
          <geom class="thin" fromto="0 0 0 0.25 0 0" mass="1.0"/>
          <body name="welded" pos="0.25 0 0" axisangle="0 1 0 30">
            <geom type="sphere" size="0.03" mass="0.2"/>
            <body name="l3" pos="0.02 0 0" zaxis="0 1 1">
              <joint name="j3" axis="0 1 0" ref="60" range="-90 170"/>
              <inertial pos="0.1 0.01 0" mass="0.6"
                        fullinertia="0.004 0.003 0.002 0.0003 -0.0002 0.0001"/>
              <geom class="thin" fromto="0 0 0 0.2 0 0"/>
              <body name="l4" pos="0.2 0 0" euler="0 0 -45">
                <joint name="j4" axis="0 0 1" range="-170 170"/>
                <geom class="thin" fromto="0 0 0 0.1 0 0" mass="0.3"/>
                <site name="tip" pos="0.1 0 0" quat="0 1 0 0"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="j1" ctrlrange="-40 40"/>
    <motor joint="j2" ctrlrange="-30 30"/>
    <motor joint="j3" ctrlrange="-20 20"/>
    <motor joint="j4" ctrlrange="-10 10"/>
  </actuator>
</mujoco>
