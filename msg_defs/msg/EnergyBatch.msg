# Energies E(x) of one DesignBatch (lower is better).

# Stamp = time the energies were computed; frame_id unused (empty).
std_msgs/Header header
# Identifier of the optimisation run (copied from the DesignBatch).
string run_id
# Optimiser iteration (copied from the DesignBatch).
uint32 iteration
# Task the energies were computed for.
TaskSpec task
# One energy per design, shape [B] (dimensionless task energy).
float64[] energies
# Simulator rollouts spent on this batch (counts against the run's budget).
uint32 simulator_calls
# Wall-clock seconds spent computing the batch [s].
float64 compute_seconds
# Of simulator_calls, how many were gradient evaluations dE/dx (Adam); 0 for CEM and random.
uint32 gradient_calls
# Lowest energy of the run up to and including this batch (the design server's topic; the
# evaluator's own topic, which knows no run, gives the lowest energy of this batch).
float64 best_energy
# Mean energy of this batch.
float64 mean_energy
