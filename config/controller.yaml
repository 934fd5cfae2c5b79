# Controller node parameters (the plant it expects is in plant.yaml).
/**:
  ros__parameters:
    policy: hjbppo             # hjbppo, hjb-greedy, ppo, hjb-vi, constant, pi, bang-bang
    checkpoint: ""             # empty: the shipped checkpoint of a learned policy
    constant_sigma: 0.18
    kp: 1.0
    ki: 10.0
