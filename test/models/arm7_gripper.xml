<!-- Test model: a 7-DoF arm with torque motors, the implicit integrator and a two-finger
     gripper whose slide joints are coupled by a tendon (driven by one position actuator)
     and an equality constraint. -->
<mujoco model="arm7_gripper">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicit" tolerance="1e-12"/>
  <!-- A tight solver tolerance: finite differences through the constraint solver (the finger
       equality) are only as exact as its tolerance, about tolerance / eps. -->
  <default>
    <joint damping="1.0" armature="0.1" frictionloss="0"/>
    <geom type="capsule" contype="0" conaffinity="0"/>
    <motor ctrlrange="-80 80"/>
    <default class="finger">
      <joint type="slide" damping="5" armature="0.01" range="0 0.04"/>
      <geom type="box" size="0.008 0.01 0.03" contype="1" conaffinity="1" condim="3"/>
    </default>
  </default>
  <worldbody>
    <body name="link0">
      <geom type="cylinder" size="0.07 0.05" mass="4"/>
      <body name="link1" pos="0 0 0.33">
        <joint name="joint1" axis="0 0 1" range="-2.9 2.9"/>
        <geom fromto="0 0 -0.2 0 0 0" size="0.06" mass="3.2"/>
        <body name="link2">
          <joint name="joint2" axis="0 1 0" range="-1.76 1.76"/>
          <geom fromto="0 0 0 0 0 0.2" size="0.06" mass="3.2"/>
          <body name="link3" pos="0 0 0.316">
            <joint name="joint3" axis="0 0 1" range="-2.9 2.9"/>
            <geom fromto="0 0 -0.1 0.08 0 0" size="0.05" mass="2.4"/>
            <body name="link4" pos="0.08 0 0">
              <joint name="joint4" axis="0 -1 0" range="-3.07 -0.07"/>
              <geom fromto="0 0 0 -0.08 0 0.3" size="0.05" mass="2.4"/>
              <body name="link5" pos="-0.08 0 0.384">
                <joint name="joint5" axis="0 0 1" range="-2.9 2.9"/>
                <geom fromto="0 0 -0.25 0 0 0" size="0.04" mass="1.2"/>
                <body name="link6">
                  <joint name="joint6" axis="0 -1 0" range="-0.02 3.75"/>
                  <geom fromto="0 0 0 0.088 0 0" size="0.04" mass="1.0"/>
                  <body name="link7" pos="0.088 0 0">
                    <joint name="joint7" axis="0 0 -1" range="-2.9 2.9"/>
                    <geom fromto="0 0 0 0 0 -0.1" size="0.035" mass="0.6"/>
                    <body name="hand" pos="0 0 -0.11">
                      <geom type="box" size="0.02 0.09 0.02" mass="0.7"/>
                      <body name="left_finger" pos="0 0 -0.05">
                        <joint name="finger_joint1" class="finger" axis="0 1 0"/>
                        <geom class="finger" pos="0 0.01 0" mass="0.05"/>
                      </body>
                      <body name="right_finger" pos="0 0 -0.05">
                        <joint name="finger_joint2" class="finger" axis="0 -1 0"/>
                        <geom class="finger" pos="0 -0.01 0" mass="0.05"/>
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
  <tendon>
    <fixed name="split">
      <joint joint="finger_joint1" coef="0.5"/>
      <joint joint="finger_joint2" coef="0.5"/>
    </fixed>
  </tendon>
  <equality>
    <joint joint1="finger_joint1" joint2="finger_joint2" solimp="0.95 0.99 0.001" solref="0.005 1"/>
  </equality>
  <actuator>
    <motor name="m1" joint="joint1"/>
    <motor name="m2" joint="joint2"/>
    <motor name="m3" joint="joint3"/>
    <motor name="m4" joint="joint4"/>
    <motor name="m5" joint="joint5"/>
    <motor name="m6" joint="joint6"/>
    <motor name="m7" joint="joint7"/>
    <general name="gripper" tendon="split" ctrlrange="0 255" gainprm="0.01568 0 0" biasprm="0 -100 -10"
             biastype="affine"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="0 0.2 0 -2.0 0 2.2 0.8 0.02 0.02" ctrl="0 0 0 0 0 0 0 128"/>
  </keyframe>
</mujoco>
