# Coolant speed command sent by a controller in answer to one PackState.
std_msgs/Header header      # stamp = time the command was computed (sim time where available)
uint32 episode              # episode of the state this command answers
uint32 step                 # step of the state this command answers (lockstep: must be the current step)
float64 sigma               # commanded coolant speed [normalised, must lie in 0..1]
string policy               # name of the policy that produced it, e.g. "hjbppo", "pi"
string controller_id        # who sent it: node name and process, e.g. "/pack/controller pid 4242" (self-declared)
string authenticator        # HMAC of the fields with the run's key (run_system.py runs; "" otherwise)
