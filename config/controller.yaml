# The beat-up controller (`ros2 run beatup beatup_controller --ros-args --params-file
# config/controller.yaml --params-file config/loom.yaml`): the physics it designs from
# come from loom.yaml (`/**`), the same values the simulated loom uses, unless a
# `/beatup_controller:` block in a file given after loom.yaml sets its own (docs/control.md,
# "The loom's truth and the controller's knowledge"); it learns J, c and K as it runs. Every value is
# its dataclass default (tests/test_controller_node.py checks that). Give this file
# before loom.yaml, so that `-p name:=value` on the command line wins over both (rcl applies
# the blocks in the order their keys first appear, and `-p` joins the `/**` block).
beatup_controller:
  ros__parameters:
    # DRRD profile (beatup_control.params.ProfileParams)
    dwell_fraction: 0.15            # - (live)
    rise_fraction: 0.35             # - (live)
    return_fraction: 0.4            # - (live)
    beat_up_velocity: 3.0           # rad/s (live)
    approach_time: 0.003            # s (live)
    back_position: 0.0              # rad (live)
    max_velocity: 25.0              # rad/s (live)
    max_acceleration: 1500.0        # rad/s^2 (live)
    max_jerk: 1000000.0             # rad/s^3 (live)
    rejoin_fraction: 0.15           # - (live)
    torque_headroom: 0.8            # - (live)
    relock_tolerance: 0.0002        # s (live)
    min_shaft_speed: 0.5            # rad/s (live)
    # feedback (beatup_control.params.FeedbackParams)
    mode: closed_loop               # closed_loop | feedforward_only | off (live)
    control_rate: 1000.0            # Hz
    weight_position: 1000000.0      # 1/rad^2 (live)
    weight_velocity: 25.0           # 1/(rad/s)^2 (live)
    weight_integral: 100000000.0    # 1/(rad*s)^2 (live)
    weight_torque: 1.0              # 1/(N*m)^2 (live)
    observer: kalman                # kalman | none (live)
    encoder_counts: 0               # counts/rev (live)
    position_noise: 0.0001          # rad (live)
    velocity_noise: 0.05            # rad/s (live)
    process_noise: 1.0              # N*m (live)
    kalman_gain: steady             # steady | time_varying (live)
    process_noise_estimate: false   # - (live)
    process_noise_min: 0.01         # N*m (live)
    integral_limit: 10.0            # N*m (live)
    min_gain_margin: 6.0            # dB (live)
    min_phase_margin: 35.0          # deg (live)
    impact_detection: 1.0           # rad/s (live)
    # learning (beatup_control.params.LearningParams)
    learning: true                  # - (live)
    learning_gain: 0.5              # - (live)
    learning_window: 10             # periods (live)
    learning_range: 0.5             # - (live)
    learning_max_damping_ratio: 0.5 # - (live)
    learning_drift: 1.0e-05         # 1/pick (live)
    learning_fell_margin: 0.01      # rad (live)
    # node (beatup_control.ros.node_params.ControllerNodeParams)
    autostart: true                 # -
    state_timeout: 0.05             # s (live)
    safe_torque: 0.0                # N*m (live)
    plausible_position: 10.0        # rad (live)
    plausible_velocity: 10000.0     # rad/s (live)
    resync_gap: 0.05                # s (live)
    mirror_effort_commands: false   # -
    publish_reference: true         # - (live)
    diagnostics_rate: 1.0           # Hz
    command_horizon: 20             # periods
    late_compensation: true         # - (live)
    design_worker: process          # process | thread
    timing_window: 2000             # periods
    thread_priority: 0              # - (SCHED_FIFO 1..99; 0: default scheduler)
    cpu_affinity: -1                # - (CPU to pin to; -1: every CPU)
    lock_memory: false              # - (mlockall)
    scheduler_slice: 300            # us (fair-scheduler time slice; 0: the kernel's)
