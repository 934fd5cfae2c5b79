# Trainer node parameters (the plant is in plant.yaml). Every training option of
# `python -m packcool_trainer.train --help` is a parameter of the same name (gae_lambda, ...);
# unset ones take TrainConfig's defaults (the paper's appendix E unless it says otherwise).
/**:
  ros__parameters:
    algorithm: hjbppo          # ppo, hjb-vi or hjbppo
    steps: 1000000
    seed: 0
    out: runs/trainer
    sims: [""]                 # simulator namespaces; "" = the trainer's own namespace; n_envs = their number
    horizon: 1024              # transitions per update, over all simulators
    timeout: 10.0              # seconds to wait for a simulator's next state
    command_timeout: 300.0     # [wall s] the watchdog each reset asks of a plant (the trainer pauses to update)
