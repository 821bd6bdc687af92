# A batch of B candidate tool designs, each a vector of D parameters.

# Stamp = time the batch was proposed; frame_id unused (empty).
std_msgs/Header header
# Identifier of the optimisation run this batch belongs to (empty outside a run).
string run_id
# Optimiser iteration that proposed the batch (0-based).
uint32 iteration
# Task the designs are meant for.
TaskSpec task
# Number of designs B.
uint32 batch_size
# Parameters per design D (task-specific design dimension).
uint32 dim
# Design parameters, row-major B x D (len(data) == batch_size * dim).
float64[] data
