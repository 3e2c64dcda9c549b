# Joint PD with gravity compensation of the 6-DoF URDF test arm (test/models/urdf_arm6.urdf, no actuators:
# each PD joint gets an ideal torque motor) at 1 kHz; a URDF has no timestep, so the spec gives one.
joints: [joint1, joint2, joint3, joint4, joint5, joint6]
posture: [0.2, -0.4, 0.8, 0.1, -0.3, 0.0]
kp: [200, 200, 150, 50, 30, 10]
kd: [10, 10, 8, 2, 1, 0.3]
gravity_compensation: true
timestep: 0.001
