<!-- Eight-legged "spider" of the paper's gain study (hand-written structure,
     leg frames generated at 45 degree spacing).  Free-floating spherical torso
     (1 kg, radius 0.1 m); per leg a hip and a knee hinge about the tangential
     axis (positive = foot down), thigh 0.15 m and shin 0.2 m capsules of 50 g.
     Only the feet (spheres, r = 0.02 m) and the torso collide, and only with
     the floor plane: 9 sphere-plane pairs, no self-collision.  Joint armature
     0.02 kg m^2 (reflected rotor inertia) keeps the explicit PD damping of the
     controller stable at timestep 4 ms for kd below about 2*armature/h = 10.
     Solver: Newton, 4 iterations, 4 line-search iterations (cheap; converged
     to ~1e-8 at rest, see test/test_jacobians.py). -->
<mujoco model="spider">
  <compiler angle="radian"/>
  <option timestep="0.004" integrator="Euler" solver="Newton" iterations="4" ls_iterations="4"
          cone="pyramidal"/>
  <default>
    <joint type="hinge" armature="0.02" damping="0"/>
    <geom contype="0" conaffinity="0" condim="3" friction="1 0.005 0.0001"/>
    <default class="limb"><geom type="capsule" size="0.015"/></default>
    <default class="foot"><geom type="sphere" size="0.02" contype="1" conaffinity="0" mass="0.01"/></default>
    <motor ctrllimited="false" gear="1"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.05" contype="0" conaffinity="1"/>
    <body name="torso" pos="0 0 1">
    <freejoint name="root"/>
    <geom name="torso" type="sphere" size="0.1" mass="1" contype="1" conaffinity="0"/>
    <body name="thigh0" pos="0.100000 0.000000 0">
      <joint name="hip0" axis="-0.000000 1.000000 0"/>
      <geom class="limb" fromto="0 0 0 0.150000 0.000000 0" mass="0.05"/>
      <body name="shin0" pos="0.150000 0.000000 0">
        <joint name="knee0" axis="-0.000000 1.000000 0"/>
        <geom class="limb" fromto="0 0 0 0.200000 0.000000 0" mass="0.05"/>
        <geom name="foot0" class="foot" pos="0.200000 0.000000 0"/>
      </body>
    </body>
    <body name="thigh1" pos="0.070711 0.070711 0">
      <joint name="hip1" axis="-0.707107 0.707107 0"/>
      <geom class="limb" fromto="0 0 0 0.106066 0.106066 0" mass="0.05"/>
      <body name="shin1" pos="0.106066 0.106066 0">
        <joint name="knee1" axis="-0.707107 0.707107 0"/>
        <geom class="limb" fromto="0 0 0 0.141421 0.141421 0" mass="0.05"/>
        <geom name="foot1" class="foot" pos="0.141421 0.141421 0"/>
      </body>
    </body>
    <body name="thigh2" pos="0.000000 0.100000 0">
      <joint name="hip2" axis="-1.000000 0.000000 0"/>
      <geom class="limb" fromto="0 0 0 0.000000 0.150000 0" mass="0.05"/>
      <body name="shin2" pos="0.000000 0.150000 0">
        <joint name="knee2" axis="-1.000000 0.000000 0"/>
        <geom class="limb" fromto="0 0 0 0.000000 0.200000 0" mass="0.05"/>
        <geom name="foot2" class="foot" pos="0.000000 0.200000 0"/>
      </body>
    </body>
    <body name="thigh3" pos="-0.070711 0.070711 0">
      <joint name="hip3" axis="-0.707107 -0.707107 0"/>
      <geom class="limb" fromto="0 0 0 -0.106066 0.106066 0" mass="0.05"/>
      <body name="shin3" pos="-0.106066 0.106066 0">
        <joint name="knee3" axis="-0.707107 -0.707107 0"/>
        <geom class="limb" fromto="0 0 0 -0.141421 0.141421 0" mass="0.05"/>
        <geom name="foot3" class="foot" pos="-0.141421 0.141421 0"/>
      </body>
    </body>
    <body name="thigh4" pos="-0.100000 0.000000 0">
      <joint name="hip4" axis="-0.000000 -1.000000 0"/>
      <geom class="limb" fromto="0 0 0 -0.150000 0.000000 0" mass="0.05"/>
      <body name="shin4" pos="-0.150000 0.000000 0">
        <joint name="knee4" axis="-0.000000 -1.000000 0"/>
        <geom class="limb" fromto="0 0 0 -0.200000 0.000000 0" mass="0.05"/>
        <geom name="foot4" class="foot" pos="-0.200000 0.000000 0"/>
      </body>
    </body>
    <body name="thigh5" pos="-0.070711 -0.070711 0">
      <joint name="hip5" axis="0.707107 -0.707107 0"/>
      <geom class="limb" fromto="0 0 0 -0.106066 -0.106066 0" mass="0.05"/>
      <body name="shin5" pos="-0.106066 -0.106066 0">
        <joint name="knee5" axis="0.707107 -0.707107 0"/>
        <geom class="limb" fromto="0 0 0 -0.141421 -0.141421 0" mass="0.05"/>
        <geom name="foot5" class="foot" pos="-0.141421 -0.141421 0"/>
      </body>
    </body>
    <body name="thigh6" pos="-0.000000 -0.100000 0">
      <joint name="hip6" axis="1.000000 -0.000000 0"/>
      <geom class="limb" fromto="0 0 0 -0.000000 -0.150000 0" mass="0.05"/>
      <body name="shin6" pos="-0.000000 -0.150000 0">
        <joint name="knee6" axis="1.000000 -0.000000 0"/>
        <geom class="limb" fromto="0 0 0 -0.000000 -0.200000 0" mass="0.05"/>
        <geom name="foot6" class="foot" pos="-0.000000 -0.200000 0"/>
      </body>
    </body>
    <body name="thigh7" pos="0.070711 -0.070711 0">
      <joint name="hip7" axis="0.707107 0.707107 0"/>
      <geom class="limb" fromto="0 0 0 0.106066 -0.106066 0" mass="0.05"/>
      <body name="shin7" pos="0.106066 -0.106066 0">
        <joint name="knee7" axis="0.707107 0.707107 0"/>
        <geom class="limb" fromto="0 0 0 0.141421 -0.141421 0" mass="0.05"/>
        <geom name="foot7" class="foot" pos="0.141421 -0.141421 0"/>
      </body>
    </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="hip0"/>
    <motor joint="knee0"/>
    <motor joint="hip1"/>
    <motor joint="knee1"/>
    <motor joint="hip2"/>
    <motor joint="knee2"/>
    <motor joint="hip3"/>
    <motor joint="knee3"/>
    <motor joint="hip4"/>
    <motor joint="knee4"/>
    <motor joint="hip5"/>
    <motor joint="knee5"/>
    <motor joint="hip6"/>
    <motor joint="knee6"/>
    <motor joint="hip7"/>
    <motor joint="knee7"/>
  </actuator>
</mujoco>
