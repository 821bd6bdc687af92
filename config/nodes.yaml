# Parameters of the three nodes (ros__parameters layout; `ros2 run ... --ros-args
# --params-file config/nodes.yaml`). The executables load this file when they are started
# without a --params-file of their own. Every parameter is declared with a description:
# `ros2 param describe /design_server bag_dir` shows it. The simulator's key matches it in
# any namespace: the members of a pool (`diffdesign up --simulators N`) run as
# /simulator_<k>/simulator and share these values.
/**/simulator:
  ros__parameters:
    engine: taichi                # ground-truth MLS-MPM engine: taichi | warp
    default_backend: ground_truth # backend when a request leaves task.backend empty
    learned_weights: ''           # weights of the learned backend ('' = shipped weights)
    max_batch: 256                # largest design batch per request
    max_frames_batch: 16          # largest batch of a request with return_frames
    publish_states: true          # publish ~/particles (PointCloud2) and ~/markers
    publish_stride: 10            # publish every n-th frame of a rollout
    design_spacing: 1.1           # x offset between the designs of a batch in the cloud [m]
    frame_id: world

evaluator:
  ros__parameters:
    mode: ros                     # ros: call the simulator node; in_process: simulate here
    default_backend: ground_truth
    engine: taichi                # used in in_process mode
    learned_weights: ''
    simulators: ['*']             # fnmatch patterns of the pool's Simulate services
    simulate_timeout: 600.0       # s per shard; a shard past it is re-run on another simulator
    unavailable_timeout: 5.0      # s a batch waits with no simulator up before it fails
    max_batch: 256                # largest batch per evaluate request
    max_frames_batch: 16          # largest batch of a request with return_frames
    shard_size: 64                # most designs per simulate call
    scheduling: goals             # goals: oldest goal first (FCFS across goals); batches: FIFO

design_server:
  ros__parameters:
    bag_dir: bags                 # one rosbag2 MCAP bag per run, <bag_dir>/<run_id>/
    record: true
    record_rollout: true          # best design re-simulated once a run: ~/rollout/* and the bag
    evaluate_service: evaluate
    evaluate_timeout: 600.0       # s per evaluate call
    max_budget: 100000            # goals asking for more simulator calls are rejected
    default_backend: ''           # '' = the evaluator's default
    max_concurrent_goals: 64      # goals over this many running get BUSY at once
    max_batch: 256                # largest batch a method may ask (the evaluator's max_batch)
    unavailable_timeout: 5.0      # s to wait for an evaluator that disappeared mid-call
    prior_dir: ''                 # prior_trainer weights_dir: newest version for goals without weights
    weights_dirs: ''              # more folders a request's weights may name (':'-separated)

prior_trainer:
  ros__parameters:
    weights_dir: priors           # prior versions prior_<task>_vNNNN.pt + prior_<task>.latest
    task: contain                 # the prior it trains
    initial_weights: ''           # start here while weights_dir has no version ('' = shipped)
    retrain_every: 256            # new examples that start a round (0: on ~/retrain only)
    backends: ['ground_truth']    # learn from these backends' energies only
    default_backend: ground_truth # backend of runs that name none (the evaluator's default)
    allow_incomplete: false       # also learn from runs that never got a result (killed)
    max_percentile: 1.0           # train on cost percentiles <= this (1: all)
    result_wait: 30.0             # s a result waits for the iterations it counts
    finetune_steps: 500           # optimiser steps of a round
    finetune_batch: 128
    finetune_lr: 0.0003
    finetune_ema: 0.99
    torch_threads: 1
    design_server: /design_server # namespace of the run topics it listens to
    bags: ['']                    # bags / folders read at start, e.g. the design server's bag_dir

foxglove_bridge:                # `diffdesign up --foxglove [PORT]`: the live view in Foxglove
  ros__parameters:
    port: 8765                    # WebSocket port (0: any free port, logged); ws://host:port
    host: 127.0.0.1               # 0.0.0.0 serves every interface (viewers on other machines)
    topics: ['/design_server/*', '/simulator/particles', '/simulator/markers',
             '/simulator_*/simulator/particles',
             '/simulator_*/simulator/markers']  # fnmatch patterns ('*' spans '/') served
