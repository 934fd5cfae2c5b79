# Controller node parameters. The controller takes the plant's grid, dt and [D, R, U, k] from the
# states it receives and the policy's own grid and parameters from its checkpoint. plant.yaml, if
# passed too, only supplies what states do not carry (heat_generation, inlet) and is checked
# against the states (a warning names what differs). See docs/deploy.md.
/**:
  ros__parameters:
    policy: hjbppo             # hjbppo, hjb-greedy, ppo, hjb-vi, constant, pi, bang-bang, mpc
    checkpoint: ""             # empty: the shipped checkpoint; must be of the policy's algorithm
                               # (hjb-greedy: its own shipped critic, pretrained/hjb-greedy.pt;
                               # it takes any checkpoint's critic: hjbppo, hjb-vi or ppo)
    constant_sigma: 0.18
    kp: 1.0
    ki: 10.0
    mpc_horizon: 200           # mpc: steps planned ahead (2 s)
    mpc_replan_interval: 10    # mpc: steps between re-plans
    mpc_iterations: 30         # mpc: L-BFGS-B iterations per re-plan
