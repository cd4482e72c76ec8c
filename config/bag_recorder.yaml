# Parameters of the `bag_recorder` node: records topics to a rosbag2 MCAP bag (raw CDR).
#   ros2 run bowden_servo_ros bag_recorder --ros-args --params-file config/bag_recorder.yaml
#   ... -p output:=runs/step_test      # the bag directory to create
# Messages are stamped with their receive time (system clock). SIGINT/SIGTERM finish the bag;
# a SIGKILL loses at most chunk_interval; a disk error stops it with exit status 1.
/**/bag_recorder:  # any namespace: /bag_recorder, /left/bag_recorder, ...
  ros__parameters:
    output: ''                 # bag directory (new or empty); '' = rosbag2_YYYY_MM_DD-HH_MM_SS
    topics: []                 # names (relative ones in the node namespace) or regular
                               # expressions on the full name ('.*' = every topic);
                               # [] = the stack's: joint_command, joint_states,
                               # servo/heater_command, servo/state, controller/state,
                               # simulator/truth, /diagnostics
    exclude_topics: []         # names or regular expressions not to record
    compression: zstd          # per chunk inside the MCAP: none, zstd or lz4
    chunk_size: 1048576        # bytes (uncompressed) that close a chunk
    chunk_interval: 1.0        # s: a chunk is written at least this often (crash loss bound)
    max_file_size: 0           # bytes: continue in a new file past it; 0 = one file
    max_file_duration: 0.0     # s of recorded time per file; 0 = one file
    discovery_period: 1.0      # s between searches for new topics
    queue_depth: 1000          # messages held per subscription while the recorder is busy
    start_paused: false        # true: nothing is recorded until ~/resume
    realtime_priority: 0       # SCHED_FIFO 1-99 for exact timing on a busy machine (needs
                               # root, CAP_SYS_NICE or ulimit -r); 0 = normal scheduling
