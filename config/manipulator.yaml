# lyap_monitor settings for the planar 2-link manipulator (dt = 1 ms per step).
# Load with:  simulator --ros-args --params-file config/manipulator.yaml   (same for monitor, optimizer;
# the /**/ keys match the nodes in any namespace)
# The robot's gains/hardware (L, m, Kp, Kd, Kc) default to the model's nominal values;
# add them under simulator.ros__parameters as double arrays to override (e.g. Kd: [8.0, 8.0]).
/**/simulator:
  ros__parameters:
    robot: manipulator
    backend: auto         # MuJoCo C on a CPU (ready in seconds), MJX on a GPU; or mjx | mujoco
    realtime: true
    rate_hz: 1000.0       # = 1/dt: real time
    perturb_scale: 0.5    # rad/s, std. dev. of a ~/perturb push
/**/monitor:
  ros__parameters:
    robot: manipulator
    window: 1000          # steps (1 s)
    hop: 100              # steps between publications (10 Hz)
    transient: 200        # steps
    backend: mjx
    method: qr
    param_source: simulator
    simulator_node: simulator
    warn_robustness: -1.0 # 1/s; nominal arm: about -17 at rest
    error_robustness: 0.0
    warn_lambda1: 0.0     # 1/s; nominal arm: about -2.4 at rest
    error_lambda1: 1.0
/**/optimizer:
  ros__parameters:
    # one ~/optimize: 12 Adam steps on the gains, both task cost and L_lambda better (measured in
    # docs/bench_optimize_node.md; choice in docs/design.md#the-optimizer-nodes-defaults)
    iterations: 12
    horizon_s: 1.0
    learning_rate: 0.1
    robustness_weight: -1.0  # s; negative: the task's weight for the gains alone (0.03 s for the arm)
    simulator_node: simulator
    timeout_s: 10.0
    warm_up_robot: manipulator
