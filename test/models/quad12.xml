<!-- Test model: a 12-DoF quadruped on a free base with torque motors, cylinder collision
     geoms, frictionless (condim 1) contacts by default and elliptic friction cones. -->
<mujoco model="quad12">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" cone="elliptic" solver="Newton" iterations="20"/>
  <default>
    <joint damping="0.3" armature="0.02"/>
    <geom condim="1" friction="0.8 0.02 0.01" contype="1" conaffinity="1"/>
    <motor ctrlrange="-40 40"/>
    <default class="foot"><geom type="sphere" condim="3"/></default>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <geom name="step" type="box" pos="1.5 0 0.05" size="0.2 0.5 0.05"/>
    <body name="trunk" pos="0 0 0.35">
      <freejoint name="root"/>
      <geom type="box" size="0.28 0.1 0.05" mass="8"/>
      <body name="FL_hip" pos="0.22 0.12 0">
        <joint name="FL_hip_abd" axis="1 0 0" range="-0.8 0.8"/>
        <geom type="cylinder" fromto="0 0 0 0 0.06 0" size="0.04" mass="0.6"/>
        <body name="FL_thigh" pos="0 0.06 0">
          <joint name="FL_hip_flex" axis="0 1 0" range="-1.5 2.5"/>
          <geom type="cylinder" fromto="0 0 0 0 0 -0.2" size="0.025" mass="1.0"/>
          <body name="FL_calf" pos="0 0 -0.2">
            <joint name="FL_knee" axis="0 1 0" range="-2.6 -0.3"/>
            <geom type="cylinder" fromto="0 0 0 0 0 -0.2" size="0.018" mass="0.25"/>
            <geom name="FL_foot" class="foot" pos="0 0 -0.2" size="0.025" mass="0.05"/>
          </body>
        </body>
      </body>
      <body name="FR_hip" pos="0.22 -0.12 0">
        <joint name="FR_hip_abd" axis="1 0 0" range="-0.8 0.8"/>
        <geom type="cylinder" fromto="0 0 0 0 -0.06 0" size="0.04" mass="0.6"/>
        <body name="FR_thigh" pos="0 -0.06 0">
          <joint name="FR_hip_flex" axis="0 1 0" range="-1.5 2.5"/>
          <geom type="cylinder" fromto="0 0 0 0 0 -0.2" size="0.025" mass="1.0"/>
          <body name="FR_calf" pos="0 0 -0.2">
            <joint name="FR_knee" axis="0 1 0" range="-2.6 -0.3"/>
            <geom type="cylinder" fromto="0 0 0 0 0 -0.2" size="0.018" mass="0.25"/>
            <geom name="FR_foot" class="foot" pos="0 0 -0.2" size="0.025" mass="0.05"/>
          </body>
        </body>
      </body>
      <body name="RL_hip" pos="-0.22 0.12 0">
        <joint name="RL_hip_abd" axis="1 0 0" range="-0.8 0.8"/>
        <geom type="cylinder" fromto="0 0 0 0 0.06 0" size="0.04" mass="0.6"/>
        <body name="RL_thigh" pos="0 0.06 0">
          <joint name="RL_hip_flex" axis="0 1 0" range="-1.5 2.5"/>
          <geom type="cylinder" fromto="0 0 0 0 0 -0.2" size="0.025" mass="1.0"/>
          <body name="RL_calf" pos="0 0 -0.2">
            <joint name="RL_knee" axis="0 1 0" range="-2.6 -0.3"/>
            <geom type="cylinder" fromto="0 0 0 0 0 -0.2" size="0.018" mass="0.25"/>
            <geom name="RL_foot" class="foot" pos="0 0 -0.2" size="0.025" mass="0.05"/>
          </body>
        </body>
      </body>
      <body name="RR_hip" pos="-0.22 -0.12 0">
        <joint name="RR_hip_abd" axis="1 0 0" range="-0.8 0.8"/>
        <geom type="cylinder" fromto="0 0 0 0 -0.06 0" size="0.04" mass="0.6"/>
        <body name="RR_thigh" pos="0 -0.06 0">
          <joint name="RR_hip_flex" axis="0 1 0" range="-1.5 2.5"/>
          <geom type="cylinder" fromto="0 0 0 0 0 -0.2" size="0.025" mass="1.0"/>
          <body name="RR_calf" pos="0 0 -0.2">
            <joint name="RR_knee" axis="0 1 0" range="-2.6 -0.3"/>
            <geom type="cylinder" fromto="0 0 0 0 0 -0.2" size="0.018" mass="0.25"/>
            <geom name="RR_foot" class="foot" pos="0 0 -0.2" size="0.025" mass="0.05"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <contact><exclude body1="trunk" body2="FL_thigh"/><exclude body1="trunk" body2="FR_thigh"/>
    <exclude body1="trunk" body2="RL_thigh"/><exclude body1="trunk" body2="RR_thigh"/></contact>
  <actuator>
    <motor name="FL_hip_abd_motor" joint="FL_hip_abd" gear="1"/>
    <motor name="FL_hip_flex_motor" joint="FL_hip_flex" gear="1"/>
    <motor name="FL_knee_motor" joint="FL_knee" gear="1"/>
    <motor name="FR_hip_abd_motor" joint="FR_hip_abd" gear="1"/>
    <motor name="FR_hip_flex_motor" joint="FR_hip_flex" gear="1"/>
    <motor name="FR_knee_motor" joint="FR_knee" gear="1"/>
    <motor name="RL_hip_abd_motor" joint="RL_hip_abd" gear="1"/>
    <motor name="RL_hip_flex_motor" joint="RL_hip_flex" gear="1"/>
    <motor name="RL_knee_motor" joint="RL_knee" gear="1"/>
    <motor name="RR_hip_abd_motor" joint="RR_hip_abd" gear="1"/>
    <motor name="RR_hip_flex_motor" joint="RR_hip_flex" gear="1"/>
    <motor name="RR_knee_motor" joint="RR_knee" gear="1"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="0 0 0.33 1 0 0 0 0 0.8 -1.6 0 0.8 -1.6 0 0.8 -1.6 0 0.8 -1.6 "/>
  </keyframe>
</mujoco>
