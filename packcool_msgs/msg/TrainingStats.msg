# Progress of a training run, published by the trainer after each update.
std_msgs/Header header      # stamp = wall time of the update
string algorithm            # "ppo", "hjb-vi" or "hjbppo"
uint64 timesteps            # environment steps collected so far
uint32 update               # number of completed updates
uint32 episodes             # completed episodes
float64 mean_episode_reward # mean cumulative reward of recent episodes [temperature unit^2]
float64 policy_loss         # PPO clipped surrogate loss (NaN for hjb-vi)
float64 value_loss          # total critic loss
float64 hjb_residual_loss   # MSE_f, the HJB residual term
float64 hjb_anchor_loss     # MSE_u, value at the equilibrium state
float64 hjb_neumann_loss    # MSE_n, gradient at the equilibrium state
float64 entropy             # policy entropy (NaN for hjb-vi)
float64 action_std          # exploration standard deviation
float64 steps_per_second    # collection + update throughput [1/s]
