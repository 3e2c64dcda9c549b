"""ROS 2 node layer: thin rclpy wrappers over the numerical core.

``simulator`` steps a robot's transition map and publishes its state,
``monitor`` estimates the Lyapunov spectrum of the incoming states, and
``optimizer`` tunes the simulator's controller gains for robustness, and
``recorder`` writes a rosbag2; ``demo`` (the README's main job) starts the
first two and tells the robot a short story through their services.  `params` (ROS parameter descriptors) and
`shutdown` (signals and teardown) are shared by the four.  Only this package
imports rclpy; everything it computes lives in the ROS-free core.
"""
