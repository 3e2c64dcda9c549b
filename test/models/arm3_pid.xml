<!-- Test model: a 3-DoF arm on torque motors (gear 2 on the shoulder), to be driven by a
     ros2_control-style PID whose integral is part of the closed loop's state. -->
<mujoco model="pid_arm3">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="Euler"/>
  <default>
    <joint damping="0.2" armature="0.02"/>
    <geom type="capsule" contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="base" pos="0 0 0.1">
      <geom type="cylinder" size="0.06 0.04" mass="2"/>
      <body name="link1" pos="0 0 0.06">
        <joint name="pan" axis="0 0 1"/>
        <geom fromto="0 0 0 0 0 0.15" size="0.04" mass="1.5"/>
        <body name="link2" pos="0 0 0.15">
          <joint name="lift" axis="0 1 0"/>
          <geom fromto="0 0 0 0.3 0 0" size="0.035" mass="1.2"/>
          <body name="link3" pos="0.3 0 0">
            <joint name="elbow" axis="0 1 0"/>
            <geom fromto="0 0 0 0.25 0 0" size="0.03" mass="0.8"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="m_pan" joint="pan" gear="2"/>
    <motor name="m_lift" joint="lift"/>
    <motor name="m_elbow" joint="elbow"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="0.3 -0.4 0.9"/>
  </keyframe>
</mujoco>
