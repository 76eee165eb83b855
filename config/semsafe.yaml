# Parameters of every semsafe_ros node, one section per node name
# (`<node> --ros-args --params-file config/semsafe.yaml`). Every parameter a node
# declares has its default here; the ranges live in the nodes' descriptors
# (see docs/ros.md). Lengths in metres, times in seconds.
gaussian_mapper:
  ros__parameters:
    frame_id: map
    camera_extrinsic: [0.0, 0.0, 0.0, 0.5, -0.5, 0.5, -0.5]  # base_T_optical: tx ty tz qw qx qy qz
    sync_tolerance: 0.02
    odom_wait: 0.5
    max_pending: 10
    depth_scale: 1000.0
    min_valid_fraction: 0.02
    publish_rate_hz: 1.0
    voxel_size: 0.03
    pixel_stride: 2
    min_depth: 0.1
    max_depth: 6.0
    max_gaussians: 500000
    information: true
    information_every: 10
    tangent_position_std: 0.0   # > 0: bound on a fused Gaussian's in-plane position std
    fusion_backend: auto   # per-frame fusion passes: auto (numba where it imports), numba, numpy
    info_backend: auto     # information model: auto (numba where it imports), numba, torch
    prior_map: ''
    save_path: gaussian_map.ply
    refine:                # photometric refinement (semsafe_ros.mapping.refine)
      mode: auto           # auto: on where CUDA exists (seconds per call on a CPU), always, never
      iterations: 10
      every: 10            # every k-th fused frame: a keyframe and a refinement call
      window: 4
      width: 160
      height: 120

semantic_labeler:
  ros__parameters:
    annotation_file: ''      # JSON boxes (semsafe_ros.mapping.semantics.load_boxes)
    class_images: false      # true: label from camera/class/image_raw
    class_table: ''          # '' = config/semantics.yaml
    default_kappa: 1.0       # geometry-only kappa
    camera_extrinsic: [0.0, 0.0, 0.0, 0.5, -0.5, 0.5, -0.5]
    sync_tolerance: 0.02
    max_views: 10
    label_rate_hz: 1.0

barrier_node:
  ros__parameters:
    frame_id: map
    epsilon: 0.1
    beta: 0.0            # 0: beta = log(M) / margin, recomputed as the map grows
    margin: 0.02
    robot_radius: 0.05
    body_offsets: [0.0]    # the car: its footprint balls ahead of base_link, with robot_radius theirs (semsafe footprint prints both)
    opacity_min: 0.1
    tolerance: 0.0001
    backend: auto          # single-query barrier: auto (numba where it imports), numba, numpy
    prior_position_var: 0.0
    h_cap: 100.0
    ground_z: -1000.0      # Gaussians below this height are ground (the demo: 0.05)
    rebuild_every: 20      # full index rebuild after this many incremental updates
    rebuild_fraction: 0.3  # rebuild when more than this fraction of the rows changed
    markers_rate_hz: 2.0
    attention_top_k: 50
    slice_half_width: 1.5
    slice_cells: 30
    camera_extrinsic: [0.0, 0.0, 0.0, 0.5, -0.5, 0.5, -0.5]
    perception:
      enabled: false
      rate_hz: 2.0
      info_threshold: 0.05
      model: footprint     # information model of I: footprint (closed form) or exact
      torch_threads: 1     # 1: the evaluation does not compete with the barrier thread
      max_age: 2.0
      max_pose_age: 1.0    # [s] h_p whose pose is older than this when it is ready: dropped

astar_planner:
  ros__parameters:
    frame_id: map
    rate_hz: 2.0
    resolution: 0.05
    z_min: -1.0
    z_max: 1.0
    opacity_min: 0.1
    robot_radius: 0.1
    inflation_margin: 0.05
    padding: 1.0
    max_deviation: 0.5
    shorter_by: 0.0
    max_cells: 16000000        # 200 x 200 m at 5 cm; a goal beyond the grid it allows is refused
    risk_inflation: false      # also inflate by each Gaussian's AV@R uncertainty term
    epsilon: 0.1               # with risk_inflation: as barrier_node's
    prior_position_var: 0.0    # with risk_inflation: as barrier_node's
    risk_step: 0.05
    risk_max: 0.5
    risk_check: false          # let through what the barrier's own clearance allows

cbf_controller:
  ros__parameters:
    rate_hz: 20.0
    trigger: timer
    output: ackermann
    frame_id: base_link
    map_frame: map             # barrier state, goal and plan in another frame are refused
    odom_timeout: 0.25
    barrier_timeout: 0.3
    max_extrapolation: 0.5     # stop when the state was evaluated farther than this away [m]
    wait_for_plan: true       # hold at rest until the planner's first path (false: no planner)
    use_perception: true
    wheelbase: 0.33
    v_min: -0.3
    v_max: 1.0
    a_max: 1.0
    a_brake: 2.0
    steer_max: 0.45
    k1: 2.0
    k2: 2.0
    gamma_p: 1.0
    lambda_delta: 10.0
    mean_hessian_retry_h: 0.1  # [m] an infeasible safety row at h_s >= this is retried with the mean Hessian (a soft-min ridge)
    perception_min_h_s: 0.15   # [m] no information seeking closer than this (demo: 3/6 -> 6/6 runs reach the goal, docs/ros.md)
    progress_window: 5.0       # [s] the perception row yields when the robot moved < progress_min in this long
    progress_min: 0.1          # [m]
    progress_hold: 5.0         # [s] for this long
    backup_hold: 2.0           # [s] held at rest against the barrier this long: back up (0: never)
    backup_distance: 0.3       # [m] per back-up, with the opposite lock
    backup_speed: 0.2          # [m/s]
    lookahead: 0.3
    v_des: 0.5
    goal_tolerance: 0.05
