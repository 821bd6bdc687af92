# Task table of Vlastelica et al. 2023, "Diffusion Generative Inverse Design", appendix
# "Particle environments", table "Task Parameters" (tab:2dfluids_tasks).
#
# Units: the domain is the unit square [0, 1] x [0, 1]; y points up; gravity points down.
# Boxes are written [left, right, bottom, top], exactly as in the paper's table.
# Every number of the paper's table is kept under the same name; where this package had to
# interpret or deviate (the paper's table is marked "TODO: find parameters"), the entry says so
# in `notes` and keeps the paper's value under `paper_*`.
#
# Design vector layout (see diffdesign_ros/physics/tasks.py):
#   chain tools:  [theta_0 .. theta_{S-1}, (shift_x, shift_y)]   relative joint angles in rad;
#                 theta_0 is the heading of the first segment w.r.t. +x, theta_k (k>0) the turn
#                 at joint k; the shift (if the task has one) moves the whole tool.
#   multi-tool:   [dx_0, dy_0, .., dx_{T-1}, dy_{T-1}]           per-tool shift from its base.

simulation:
  # Rollout length (paper: 150 for every task) and the MPM discretisation, see README "Physics".
  frames: 150
  substeps_per_frame: 25        # substep dt = frame_dt / substeps_per_frame = 4e-4 s
  frame_dt: 0.01                # s; 150 frames = 1.5 s of simulated time
  n_grid: 64                    # grid nodes per side, dx = 1 / 64
  particles_per_box_side: 16    # 16 x 16 = 256 fluid particles per 0.1 x 0.1 fluid box
  bulk_modulus: 400.0           # E of the weakly compressible water (mpm88 model)
  gravity: 9.8
  wall_cells: 3                 # grid cells next to each wall with the wall boundary condition
  tool_radius: 0.008            # capsule radius of tool and obstacle segments (half thickness)
  goal_points: 64               # goal points x* drawn from the reward box(es) per task

design_bounds:
  joint_angle: 0.7853981633974483   # |theta_k| <= pi / 4
  shift: [[-0.15, 0.15], [-0.15, 0.10]]   # chain-tool shift bounds [[x_lo, x_hi], [y_lo, y_hi]]
  multitool_shift: [[-0.3, 0.3], [-0.25, 0.25]]

tasks:
  contain:
    description: >-
      Contain the fluid near a goal c = (x, y) above the floor with one 16-joint tool.
    fluid_boxes: [[0.2, 0.3, 0.5, 0.6]]
    reward_boxes: [[0.4, 0.6, 0.1, 0.3]]
    sigma: 0.1
    tool: {kind: chain, n_tools: 1, segments: 16, length: 0.8, anchor: [0.15, 0.35]}
    shift: false
    # c is the centre of the reward box; the box keeps its size and moves with c.
    goal: [0.5, 0.2]
    # In-distribution range of c: the reward box stays under the tool's reach, right of the
    # falling fluid and above the floor's wall band. Optimisation datasets draw c from here.
    goal_range: [[0.35, 0.65], [0.15, 0.25]]
    obstacles: []
  contain_shift:
    description: Contain with an optional (x, y) shift of the whole tool (paper, Contain task).
    fluid_boxes: [[0.2, 0.3, 0.5, 0.6]]
    reward_boxes: [[0.4, 0.6, 0.1, 0.3]]
    sigma: 0.1
    tool: {kind: chain, n_tools: 1, segments: 16, length: 0.8, anchor: [0.15, 0.35]}
    shift: true
    goal: [0.5, 0.2]
    goal_range: [[0.35, 0.65], [0.15, 0.25]]
    obstacles: []
  ramp:
    description: Transport the fluid to the far lower corner.
    fluid_boxes: [[0.2, 0.3, 0.5, 0.6]]
    reward_boxes: [[0.8, 1.0, 0.0, 0.2]]
    sigma: 0.1
    tool: {kind: chain, n_tools: 1, segments: 16, length: 0.8, anchor: [0.15, 0.35]}
    shift: false
    obstacles: []
  obstacle:
    description: >-
      Bring the fluid into a cup around the goal point, past a barrier halfway between the
      cup and the fluid.
    fluid_boxes: [[0.45, 0.55, 0.5, 0.6]]
    reward_boxes: [[0.2, 0.2, 0.2, 0.2]]
    sigma: 0.05
    tool: {kind: chain, n_tools: 1, segments: 16, length: 0.6, anchor: [0.25, 0.35]}
    shift: true
    obstacles:
      - {name: barrier, points: [[0.36, 0.0], [0.36, 0.30]]}
      - {name: cup, points: [[0.12, 0.27], [0.12, 0.12], [0.28, 0.12], [0.28, 0.27]]}
    notes: >-
      The paper gives the obstacles only in words ("barrier halfway between cup and fluid, cup
      around goal"); the barrier and cup polylines above are this package's reading of them.
  bimodal:
    description: Two fluid sources and two reward regions; the reward has two modes.
    fluid_boxes: [[0.25, 0.35, 0.5, 0.6], [0.65, 0.75, 0.5, 0.6]]
    reward_boxes: [[0.25, 0.35, 0.1, 0.2], [0.65, 0.75, 0.1, 0.2]]
    sigma: 0.1
    tool: {kind: chain, n_tools: 1, segments: 16, length: 0.4, anchor: [0.3, 0.45]}
    paper_anchor: [0.3, 0.6]
    shift: true
    obstacles: []
    notes: >-
      The paper's anchor y = 0.6 puts the flat tool on the top face of both fluid boxes, inside
      the initial fluid; the anchor is lowered to y = 0.45, below the fluid, as in the other
      tasks where the flat tool starts below the fluid.
  multitool:
    description: Sixteen disjoint one-segment tools whose shifts are the design.
    fluid_boxes: [[0.2, 0.3, 0.5, 0.6]]
    reward_boxes: [[0.2, 0.3, 0.2, 0.5]]
    sigma: 0.1
    # Tool i has its left end at anchor + i * spacing before its shift, so the flat design
    # (all shifts 0) lays the 16 tools, overlapping by half, as one flat tool from x = 0.15 to
    # x = 1.0 (the right wall) at y = 0.35, like the flat tool of Contain.
    tool: {kind: multi, n_tools: 16, segments: 1, length: 0.1, anchor: [0.15, 0.35],
           spacing: [0.05, 0.0]}
    shift: true
    obstacles: []
    notes: >-
      The paper's "Tool position (left) [0.15-0.2, 0.35-0.4]" is read as the left end of the
      first tool; the per-tool base spacing is this package's choice.
