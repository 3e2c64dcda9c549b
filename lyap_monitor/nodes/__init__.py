"""ROS 2 node layer: thin rclpy wrappers over the numerical core.

``simulator`` steps a robot's transition map and publishes its state,
``monitor`` estimates the Lyapunov spectrum of the incoming states, and
``optimizer`` tunes the simulator's controller gains for robustness.  The
helpers (`conversions`, `params`, `shutdown`, `window`) hold the parts that
can be tested without DDS.
"""
