# Outside both chain16 families (three walls, the tool shifted): for bench/bootstrap_scenes.sh.
name: three_walls
description: Pour the water over three low walls into the far right corner.
fluid_boxes: [[0.2, 0.3, 0.55, 0.65]]
reward_boxes: [[0.8, 1.0, 0.0, 0.2]]
sigma: 0.1
tool: {kind: chain, n_tools: 1, segments: 16, length: 0.7, anchor: [0.15, 0.42]}
shift: true
obstacles:
  - {name: wall0, points: [[0.4, 0.0], [0.4, 0.12]]}
  - {name: wall1, points: [[0.55, 0.0], [0.55, 0.18]]}
  - {name: wall2, points: [[0.7, 0.0], [0.7, 0.12]]}
