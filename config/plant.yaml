# The plant, read by every node (sim, controller, trainer) and by the CLIs: one source of truth.
# ROS 2 parameter-file layout; the parameters appear as plant.<name> on each node.
/**:
  ros__parameters:
    plant:
      nx: 101                  # grid nodes on [0, 1] (dx = 0.01)
      dt: 0.01                 # time step [s]; v sigma dt / dx must stay <= 1
      diffusion: 0.01          # D
      resistance: 2.0          # R
      inlet_temperature: -5.0  # U, coolant temperature at the inlet
      heat_generation: exp     # exp: h(u) = a + exp(k u); linear: h(u) = a + k u
      heat_rate: 0.1           # k
      heat_offset: 0.0         # a
      heat_capacity: 1.0       # C in C u_t = D u_xx + h(u) + (w - u)/R
      coolant_speed: 1.0       # v in w_t = -v sigma w_x + (u - w)/R
      episode_steps: 1000      # t in [0, 10]
      fourier_modes: 10        # C_0 .. C_9
      ic_amplitude: 2.0        # C_n ~ U(-2, 2)
      inlet: exact             # exact (w(0,t) = U for sigma > 0) or reference (the authors' row)
      newton_tolerance: 1.0e-12
      newton_max_iterations: 25
      blowup_limit: 1000.0
