<!-- Quadruped of the paper's gait study (hand-written).  Forward is +y, up +z,
     so "left" is -x.  Box torso 0.3 x 0.6 x 0.1 m, 6 kg, on a free joint.
     Legs FL, FR, RL, RR: hip flexion-extension HFE and knee KFE, both about
     +x (positive swings the distal segment forward, towards +y); thigh and
     shin 0.2 m capsules (0.5 kg, 0.3 kg), foot spheres r = 0.025 m.
     Only feet and torso collide, only with the floor (5 pairs).
     Joint armature 0.02 kg m^2 (reflected rotor inertia).  Euler, timestep
     2 ms (5 substeps per 10 ms control period), Newton solver with 4
     iterations and 4 line-search iterations. -->
<mujoco model="quadruped">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="Euler" solver="Newton" iterations="4" ls_iterations="4"
          cone="pyramidal"/>
  <default>
    <joint type="hinge" axis="1 0 0" armature="0.02" damping="0"/>
    <geom contype="0" conaffinity="0" condim="3" friction="1 0.005 0.0001"/>
    <default class="thigh"><geom type="capsule" size="0.025" fromto="0 0 0 0 0 -0.2" mass="0.5"/></default>
    <default class="shin"><geom type="capsule" size="0.02" fromto="0 0 0 0 0 -0.2" mass="0.3"/></default>
    <default class="foot"><geom type="sphere" size="0.025" pos="0 0 -0.2" mass="0.05" contype="1"/></default>
    <motor ctrllimited="false" gear="1"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.05" conaffinity="1"/>
    <body name="base" pos="0 0 0.4">
      <freejoint name="root"/>
      <geom name="base" type="box" size="0.15 0.3 0.05" mass="6" contype="1"/>
      <body name="FL_thigh" pos="-0.18 0.25 0">
        <joint name="FL_HFE"/>
        <geom class="thigh"/>
        <body name="FL_shin" pos="0 0 -0.2">
          <joint name="FL_KFE"/>
          <geom class="shin"/>
          <geom name="FL_foot" class="foot"/>
        </body>
      </body>
      <body name="FR_thigh" pos="0.18 0.25 0">
        <joint name="FR_HFE"/>
        <geom class="thigh"/>
        <body name="FR_shin" pos="0 0 -0.2">
          <joint name="FR_KFE"/>
          <geom class="shin"/>
          <geom name="FR_foot" class="foot"/>
        </body>
      </body>
      <body name="RL_thigh" pos="-0.18 -0.25 0">
        <joint name="RL_HFE"/>
        <geom class="thigh"/>
        <body name="RL_shin" pos="0 0 -0.2">
          <joint name="RL_KFE"/>
          <geom class="shin"/>
          <geom name="RL_foot" class="foot"/>
        </body>
      </body>
      <body name="RR_thigh" pos="0.18 -0.25 0">
        <joint name="RR_HFE"/>
        <geom class="thigh"/>
        <body name="RR_shin" pos="0 0 -0.2">
          <joint name="RR_KFE"/>
          <geom class="shin"/>
          <geom name="RR_foot" class="foot"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="FL_HFE"/>
    <motor joint="FL_KFE"/>
    <motor joint="FR_HFE"/>
    <motor joint="FR_KFE"/>
    <motor joint="RL_HFE"/>
    <motor joint="RL_KFE"/>
    <motor joint="RR_HFE"/>
    <motor joint="RR_KFE"/>
  </actuator>
</mujoco>
