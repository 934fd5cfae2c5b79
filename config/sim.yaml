# Simulator node parameters (the plant itself is in plant.yaml).
/**:
  ros__parameters:
    mode: lockstep             # lockstep (one step per command) or realtime (timer)
    rate: 100.0                # realtime: steps per second at real_time_factor 1 (1/dt)
    real_time_factor: 1.0      # realtime: 10.0 runs ten times faster than wall time
    command_timeout: 0.5       # watchdog [wall s]: no valid command -> fail-safe sigma
    fail_safe_sigma: 1.0       # full cooling is the safe side for a battery
    seed: 0                    # episode k starts from the initial condition drawn with seed + k
    episodes: 0                # stop after this many episodes (0 = run until shut down)
    start_next_episode: true   # false: after an episode, wait for a reset (run_system.py sets it for training)
    plant_name: ""             # name published in PackState.plant ("": the plant_model, pde or lumped)
    retransmit_interval: 0.1   # [wall s] lockstep: republish an unanswered state (late joiners)
    startup_grace: 30.0        # [wall s] the watchdog waits this long for the very first command
    max_command_lag: 5         # realtime: a command may answer a state at most this many steps old
    scheduler_slice: 0.0001    # [s] this node's time slice (Linux 6.12+ EEVDF): woken, it preempts a busy task at once; 0: kernel's
    wait_for_subscribers: 0    # publish step 0 once this many state subscribers + a command publisher match
    wait_for_nodes: ""         # ...and once these nodes (e.g. recorder,controller) subscribe, all subscriptions matched
    plant_model: pde           # pde (the PDE stepper) or lumped (N cells in a coolant loop, scipy ODEs)
    cells: 8                   # lumped: number of cells
    conductance: 0.5           # lumped: cell-to-cell conductance [1/s]
