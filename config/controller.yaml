# Controller node parameters (the plant it expects is in plant.yaml).
/**:
  ros__parameters:
    policy: hjbppo             # hjbppo, hjb-greedy, ppo, hjb-vi, constant, pi, bang-bang, mpc
    checkpoint: ""             # empty: the shipped checkpoint of a learned policy
    constant_sigma: 0.18
    kp: 1.0
    ki: 10.0
    mpc_horizon: 200           # mpc: steps planned ahead (2 s)
    mpc_replan_interval: 10    # mpc: steps between re-plans
    mpc_iterations: 30         # mpc: L-BFGS-B iterations per re-plan
