# A task definition of your own: the schema of one config/tasks.yaml entry (validated by
# diffdesign_ros/physics/definitions.py, which names the failing field and bounds everything
# that costs compute: at most 4 fluid boxes and 2048 particles, 64 tool segments, 8 obstacle
# polylines of 32 points, 300 frames, a 128-cell grid).
#   diffdesign tasks validate config/example_scene.yaml
#   diffdesign simulate --task-file config/example_scene.yaml --design random --png out/s.png
#   diffdesign optimize --up --task-file config/example_scene.yaml --method cmaes --budget 256
# Sent over ROS as TaskSpec.definition (this text, or its JSON); recorded in the run's bag.
# `diffdesign tasks show ramp` prints a table task in this form, every section explicit.
name: pour_past_wall
description: Pour the water past a low wall into the right half of the floor.
fluid_boxes: [[0.2, 0.3, 0.55, 0.65]]       # [left, right, bottom, top], unit domain
reward_boxes: [[0.65, 0.85, 0.0, 0.15]]
sigma: 0.1                                   # RBF width of the energy
tool: {kind: chain, n_tools: 1, segments: 12, length: 0.6, anchor: [0.15, 0.4]}
shift: false                                 # true: the design also moves the whole tool
obstacles:
  - {name: wall, points: [[0.55, 0.0], [0.55, 0.2]]}
# optional: design_bounds {joint_angle, shift} override the table's; simulation {frames} is the
# one simulation setting a scene sets for itself (the MPM's time step and grid are the table's);
# goal [x, y] and goal_range make the reward box a goal c.
simulation: {frames: 150}
