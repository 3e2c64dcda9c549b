<!-- Planar 2-link arm of the paper's manipulator case study (hand-written).
     Plane x-y, gravity along -y.  Hinges about +z, so q > 0 is counterclockwise.
     Point masses m1, m2 at the link ends (explicit <inertial>, radius of gyration
     1 cm as a small regularising inertia); the capsules are massless visuals.
     These nominal values (L = 1, 1 m; m = 0.5, 0.5 kg) are overwritten by
     lyap_monitor.systems.manipulator for other hardware parameters. -->
<mujoco model="manipulator">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.001" gravity="0 -9.81 0" integrator="Euler">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="link1" pos="0 0 0">
      <joint name="q1" type="hinge" axis="0 0 1"/>
      <inertial pos="1 0 0" mass="0.5" diaginertia="5e-05 5e-05 5e-05"/>
      <geom name="link1" type="capsule" pos="0.5 0 0" euler="0 1.5707963267948966 0" size="0.02 0.5" contype="0" conaffinity="0" mass="0"/>
      <body name="link2" pos="1 0 0">
        <joint name="q2" type="hinge" axis="0 0 1"/>
        <inertial pos="1 0 0" mass="0.5" diaginertia="5e-05 5e-05 5e-05"/>
        <geom name="link2" type="capsule" pos="0.5 0 0" euler="0 1.5707963267948966 0" size="0.02 0.5" contype="0" conaffinity="0" mass="0"/>
        <site name="ee" pos="1 0 0" size="0.03"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="q1" joint="q1" gear="1" ctrllimited="false"/>
    <motor name="q2" joint="q2" gear="1" ctrllimited="false"/>
  </actuator>
</mujoco>
