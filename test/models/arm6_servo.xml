<!-- Test model: a 6-DoF arm driven by the position servos of the model itself
     (general actuators, gain kp, bias -kp q - kv qdot), as published arm models are. -->
<mujoco model="servo_arm6">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="Euler"/>
  <default>
    <joint damping="0.5" armature="0.05"/>
    <geom type="capsule" contype="0" conaffinity="0" rgba="0.7 0.7 0.8 1"/>
    <general gaintype="fixed" biastype="affine" ctrlrange="-3.1 3.1"/>
    <default class="big"><general gainprm="2500" biasprm="0 -2500 -120"/></default>
    <default class="small"><general gainprm="800" biasprm="0 -800 -40"/></default>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1" contype="1" conaffinity="1"/>
    <body name="base" pos="0 0 0.1">
      <geom type="cylinder" size="0.08 0.05" mass="4"/>
      <body name="link1" pos="0 0 0.08">
        <joint name="shoulder_pan" axis="0 0 1" range="-3 3"/>
        <geom fromto="0 0 0 0 0 0.2" size="0.06" mass="3"/>
        <body name="link2" pos="0 0 0.2">
          <joint name="shoulder_lift" axis="0 1 0" range="-2.5 2.5"/>
          <geom fromto="0 0 0 0.4 0 0" size="0.05" mass="2.5"/>
          <body name="link3" pos="0.4 0 0">
            <joint name="elbow" axis="0 1 0" range="-2.8 2.8"/>
            <geom fromto="0 0 0 0.35 0 0" size="0.04" mass="1.8"/>
            <body name="link4" pos="0.35 0 0">
              <joint name="wrist_1" axis="1 0 0"/>
              <geom fromto="0 0 0 0.08 0 0" size="0.035" mass="0.8"/>
              <body name="link5" pos="0.08 0 0">
                <joint name="wrist_2" axis="0 1 0"/>
                <geom fromto="0 0 0 0.06 0 0" size="0.03" mass="0.6"/>
                <body name="link6" pos="0.06 0 0">
                  <joint name="wrist_3" axis="1 0 0"/>
                  <geom type="box" size="0.03 0.04 0.02" mass="0.4"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <general name="a_shoulder_pan" joint="shoulder_pan" class="big"/>
    <general name="a_shoulder_lift" joint="shoulder_lift" class="big"/>
    <general name="a_elbow" joint="elbow" class="big"/>
    <general name="a_wrist_1" joint="wrist_1" class="small"/>
    <general name="a_wrist_2" joint="wrist_2" class="small"/>
    <general name="a_wrist_3" joint="wrist_3" class="small"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="0.3 -0.6 1.2 0.2 -0.5 0.1" ctrl="0.3 -0.6 1.2 0.2 -0.5 0.1"/>
  </keyframe>
</mujoco>
