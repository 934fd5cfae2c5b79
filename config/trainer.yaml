# Trainer node parameters (the plant is in plant.yaml). Paper appendix E defaults.
/**:
  ros__parameters:
    algorithm: hjbppo          # ppo, hjb-vi or hjbppo
    steps: 1000000
    seed: 0
    out: runs/trainer
    sims: [""]                 # simulator namespaces; "" = the trainer's own namespace
    horizon: 1024
    epochs: 10
    minibatch_size: 64
    checkpoint_interval: 10
    timeout: 10.0
