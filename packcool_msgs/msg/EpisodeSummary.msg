# Summary published by the simulator when an episode ends.
std_msgs/Header header      # stamp = simulation time at the end of the episode
uint32 episode              # episode counter of this simulator
int64 seed                  # seed the initial condition was drawn with (-1 if given explicitly)
float64[] coefficients      # Fourier coefficients C_n of the initial pack temperature [plant temperature unit]
uint32 steps                # steps taken in this episode
float64 cumulative_reward   # sum of rewards over the episode [temperature unit^2]
float64 u_min               # minimum pack temperature seen [plant temperature unit]
float64 u_max               # maximum pack temperature seen [plant temperature unit]
float64 u_mean              # time- and space-averaged pack temperature [plant temperature unit]
float64 sigma_mean          # mean applied coolant speed [normalised]
uint32 rejected_commands    # commands rejected during the episode (non-finite, out of range, stale)
uint32 fail_safe_steps      # steps that used the fail-safe sigma
bool terminated             # ended by a blow-up
bool truncated              # ended by the step limit
string policy               # policy seen in the commands (last one)
string[] controllers        # every sender whose commands were applied: "<controller_id> (<policy>)"
string run_id               # the sim's run_id parameter (run_system.py sets one per run; "" otherwise)
string authenticator        # HMAC of the fields with the run's key (run_system.py runs; "" otherwise)
