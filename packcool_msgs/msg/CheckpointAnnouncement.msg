# A trainer wrote a new checkpoint; controllers may hot-reload it.
std_msgs/Header header      # stamp = wall time the file was written
string path                 # absolute path of the checkpoint file
string algorithm            # "ppo", "hjb-vi" or "hjbppo"
uint64 timesteps            # environment steps the checkpoint was trained for
