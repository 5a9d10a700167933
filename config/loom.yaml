# The loom: `/**` holds the physics and the loom speed, read by every node that models or
# controls this loom (loom_sim and beatup_controller), so each value lives in one place;
# `loom_sim` holds what only the simulated loom needs. Every value is its dataclass
# default (tests/test_sim_params.py checks that); units, ranges and which parameters are
# live: README.md. Use: --ros-args --params-file config/loom.yaml
# (node blocks come before `/**` so that `-p name:=value` on the command line wins over
#  both: rcl applies the blocks in file order, and `-p` joins the `/**` block)
loom_sim:
  ros__parameters:
    # node (beatup_sim.ros.node_params.LoomNodeParams)
    mode: realtime                  # realtime | lockstep
    sim_rate: 2000.0                # Hz
    state_rate: 1000.0              # Hz
    command_timeout: 0.003          # s (live)
    safe_torque: 0.0                # N*m (live)
    safe_damping: 5.0               # N*m*s/rad (live)
    max_command: 1000.0             # N*m
    encoder_counts: 0               # counts/rev (live)
    velocity_noise: 0.0             # rad/s (live)
    seed: 0                         # -
    diagnostics_rate: 1.0           # Hz
    max_catch_up: 10                # periods
    start_on_command: false         # - (realtime: stand still until the first command)
    lockstep_resend: 0.5            # s
    drop_states: 0.0                # - (live)
    drop_seed: 1                    # -
    thread_priority: 0              # - (SCHED_FIFO 1..99; 0: default scheduler)
    cpu_affinity: -1                # - (CPU to pin to; -1: every CPU)
    lock_memory: false              # - (mlockall)
    scheduler_slice: 300            # us (fair-scheduler time slice; 0: the kernel's)
    drop_commands: 0                # periods (live)
    drop_commands_every: 211        # periods (live)
/**:
  ros__parameters:
    # beater and fell (beatup_sim.model.BeaterParams)
    shaft_inertia: 0.003            # kg*m^2
    beater_inertia: 0.012           # kg*m^2
    shaft_stiffness: 30.0           # N*m/rad
    damping: 0.03                   # N*m*s/rad
    max_displacement: 0.35          # rad
    beater_length: 0.15             # m
    shed_angle: 0.3                 # rad
    fell_position: 0.28             # rad (live)
    torque_limit: 40.0              # N*m
    impact_model: paper             # paper | newton (live)
    restitution: 0.5                # - (live)
    fell_tolerance: 1.0e-09         # rad
    # main shaft (beatup_sim.model.ShaftParams)
    picks_per_minute: 300.0         # ppm (live)
    run_up_time: 0.0                # s
