# Joint PD of the 12-DoF test quadruped (test/models/quad12.xml) standing on its keyframe posture.
joints: [FL_hip_abd, FL_hip_flex, FL_knee, FR_hip_abd, FR_hip_flex, FR_knee,
         RL_hip_abd, RL_hip_flex, RL_knee, RR_hip_abd, RR_hip_flex, RR_knee]
posture: [0, 0.8, -1.6, 0, 0.8, -1.6, 0, 0.8, -1.6, 0, 0.8, -1.6]
kp: [80, 80, 80, 80, 80, 80, 80, 80, 80, 80, 80, 80]
kd: [2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2]
