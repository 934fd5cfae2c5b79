# Controller node parameters. The controller takes the plant's grid, dt and parameters (by name) from
# the states it receives and the policy's own grid and parameters from its checkpoint. plant.yaml, if
# passed too, only supplies what states do not carry and is checked against the states (a warning
# names what differs). See docs/deploy.md.
# The classical and MPC options (constant_sigma, kp, ki, mpc_horizon, mpc_replan_interval,
# mpc_iterations, mpc_segment; MPC's durations in seconds of plant time) have their defaults in
# packcool_controller.options.ControllerOptions;
# `packcool-controller --help` lists them with their ranges. Set any of them here to override.
# calibration_ics (24): the plant-aware hjbppo and hjb-greedy choose their trigger on that many tuning ICs
# of the plant's model at start, 1-3 s on an idle 2-core machine (0: the checkpoint's own trigger).
# mpc_asynchronous (false): mpc re-plans in a background thread, for a realtime plant (run_system.py
# sets it from --mode).
# scheduler_slice (0.0001 s): the kernel's time slice for this node's threads (Linux 6.12+), as the sim's
# (config/sim.yaml): a state is answered at once, not after another busy process's slice; 0: the kernel's.
/**:
  ros__parameters:
    policy: hjbppo             # hjbppo, hjb-greedy, ppo, hjb-vi, constant, pi, bang-bang, mpc
    checkpoint: ""             # empty: the shipped checkpoint; must be of the policy's algorithm
                               # (hjb-greedy: its own shipped critic, pretrained/hjb-greedy.pt;
                               # it takes any checkpoint's critic: hjbppo, hjb-vi or ppo)
