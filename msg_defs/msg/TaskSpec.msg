# Which inverse-design task to solve and how to evaluate it.

# Task name from the task table (config/tasks.yaml), e.g. "contain"; with a definition: its name or empty.
string name
# Task goal parameters (task-specific units, e.g. target point [m] in the 2D domain); empty = the task's default goal.
float64[] goal
# Simulator used for energies: "ground_truth" (MLS-MPM) or "learned" (GNS); empty = the node's default.
string backend
# The task as YAML/JSON text of one config/tasks.yaml entry (physics/definitions.py); empty = by name.
string definition
