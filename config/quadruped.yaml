# lyap_monitor settings for the quadruped (floating base, 8 joints, sinusoidal gait, dt = 10 ms).
# Load with --ros-args --params-file config/quadruped.yaml.  The gait (A0, A1, F0, F1, P0, P1,
# delta, kp, kd) defaults to the model's baseline; override under simulator.ros__parameters.
/**/simulator:
  ros__parameters:
    robot: quadruped
    backend: mujoco
    realtime: true
    rate_hz: 100.0        # = 1/dt
    perturb_scale: 0.2
/**/monitor:
  ros__parameters:
    robot: quadruped
    window: 500           # steps (5 s, several gait cycles)
    hop: 50               # steps (2 Hz)
    transient: 100
    backend: fd
    max_threads: 2        # MuJoCo C rollout threads (no GIL): one per core
    fd_differences: forward  # half the cost of centred; window sums within 0.2 % (docs/bench_jacobians.md)
    method: qr
    param_source: simulator
    simulator_node: simulator
    warn_robustness: -1.0
    error_robustness: 0.0
    warn_lambda1: 1.0     # a gait is a limit cycle: lambda1 near 0 is expected
    error_lambda1: 5.0
/**/optimizer:
  ros__parameters:
    iterations: 5         # cost and L_lambda both better from the 1st iteration on; 5 fit a call in 60 s
    horizon_s: 2.0
    learning_rate: 0.05
    gradient_differences: forward  # K + 1 = 10 rollouts per gradient instead of 19 (docs/design.md#forward-difference-gradients)
    simulator_node: simulator
    timeout_s: 10.0
    warm_up_robot: ""
