# lyap_monitor settings for the spider (floating torso, 16 hinges, plane contact).
# Load with --ros-args --params-file config/spider.yaml.  θ (kp, kd) defaults to the model's
# nominal values; override them under simulator.ros__parameters (doubles).
/**/simulator:
  ros__parameters:
    robot: spider
    backend: mujoco       # MuJoCo C: faster than MJX for one contact step on a CPU (docs/bench_jacobians.md)
    realtime: true
    perturb_scale: 0.2
/**/monitor:
  ros__parameters:
    robot: spider
    window: 1000
    hop: 100
    transient: 200
    backend: fd           # MuJoCo C finite differences: the CPU's fastest for contact models
    max_threads: 2        # MuJoCo C rollout threads (no GIL): one per core
    fd_differences: forward  # half the cost of centred, same window sums to 1e-6 (docs/bench_jacobians.md)
    method: qr
    param_source: simulator
    simulator_node: simulator
    warn_robustness: -1.0
    error_robustness: 0.0
    warn_lambda1: 0.5
    error_lambda1: 5.0
/**/optimizer:
  ros__parameters:
    iterations: 5         # cost and L_lambda both better at every iteration; a call well within 60 s
    horizon_s: 0.8        # fall (0.4 s), landing and settling
    learning_rate: 0.2
    gradient_differences: forward  # K + 1 = 3 rollouts per gradient (docs/design.md#forward-difference-gradients)
    simulator_node: simulator
    timeout_s: 10.0
    warm_up_robot: ""     # compile on the first call instead
