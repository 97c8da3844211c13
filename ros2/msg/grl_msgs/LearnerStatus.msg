# The state of a G-RL training session's learner after an update.
std_msgs/Header header
# The session's id as the server names it.
string session_id
# The learner's generation (update count).
uint32 generation
# Episodes evaluated so far.
uint64 evaluations
# The best episode return so far.
float64 best_return
# The mean episode return of the last generation.
float64 mean_return
# The exploration step size (sigma) of the learner.
float64 sigma
