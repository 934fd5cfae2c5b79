# Discretised state of one battery pack and its coolant after a simulator step.
std_msgs/Header header      # stamp = simulation time t; frame_id = plant name
uint32 episode              # episode counter of this simulator, from 0
uint32 step                 # steps taken in this episode (0 = initial state); commands answer this
float64 t                   # simulation time [s] (step * dt)
float64 dt                  # simulator time step [s]
float64 x0                  # position of the first grid node [normalised pack length, 0..1]
float64 dx                  # uniform node spacing [normalised pack length]; x_i = x0 + i * dx
float64[] u                 # pack (battery) temperature at each node [plant temperature unit]
float64[] w                 # coolant temperature at each node [plant temperature unit]
float64 sigma               # coolant speed applied during the last step [normalised, 0..1]
float64 reward              # reward of the last step: -dx * sum(u^2) [temperature unit^2]
bool terminated             # episode ended by a blow-up (non-finite or |u| above the limit)
bool truncated              # episode ended by its step limit
bool fail_safe              # the last step used the fail-safe sigma (no valid command in time)
string authenticator        # HMAC of the fields with the run's key (run_system.py runs; "" otherwise)
string plant                # plant model name, e.g. "pde" or "lumped"
string[] parameter_names    # the plant's parameters by name, the ones it has (docs/plant-interface.md), e.g.
                            # "diffusion", "resistance", "inlet_temperature", "heat_rate", "heat_offset", ...
float64[] parameter_values  # one value per name; a kind is its index (heat_generation: 0 exp, 1 linear)
float64[] plant_parameters  # older positional form [D, R, U, k], read where parameter_names is empty
