# Joint PD with gravity compensation of the 7-DoF test arm (test/models/arm7_gripper.xml) at 1 kHz (one 1 ms physics step per control period); the two
# finger joints are held at their keyframe values.
joints: [joint1, joint2, joint3, joint4, joint5, joint6, joint7]
posture: [0, 0.2, 0, -2.0, 0, 2.2, 0.8]
kp: [400, 400, 300, 300, 100, 100, 50]
kd: [40, 40, 30, 30, 10, 10, 5]
gravity_compensation: true
substeps: 1
hold: [finger_joint1, finger_joint2]
