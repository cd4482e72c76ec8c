# Parameters of the `bag_player` node: plays a rosbag2 MCAP bag at its recorded timing.
#   ros2 run bowden_servo_ros bag_player --ros-args --params-file config/bag_player.yaml \
#     -p bag:=runs/step_test
# Each topic keeps the reliability and durability it was recorded with (rosbag2's rule).
# With loop, bag time (and /clock) jumps back to start_offset at each new pass.
/**/bag_player:  # any namespace: /bag_player, /left/bag_player, ...
  ros__parameters:
    bag: ''                    # a bag directory or one .mcap file (required)
    rate: 1.0                  # bag s per wall s, 0.1 .. 10; can change while playing
    loop: false                # play again from start_offset at the end
    start_offset: 0.0          # s of bag time skipped from the first message
    duration: 0.0              # s of bag time played from start_offset; 0 = to the end
    clock: 0.0                 # Hz of /clock carrying the bag time; 0 = no /clock
    follow_clock: false        # play at the recorded times on the graph's /clock (sim time)
    topics: []                 # recorded names (relative ones in the node namespace) or
                               # regular expressions to play; [] = all
    exclude_topics: []         # recorded names or regular expressions not to play
    remap: []                  # 'from:=to' pairs: publish a recorded topic under another name
    qos_overrides: []          # 'TOPIC:reliability=reliable|best_effort,
                               #  durability=volatile|transient_local,depth=N'
    start_paused: false        # true: nothing is played until ~/resume
    delay: 0.0                 # s to wait before the first message (for subscribers)
    realtime_priority: 0       # SCHED_FIFO 1-99 for exact timing on a busy machine (needs
                               # root, CAP_SYS_NICE or ulimit -r); 0 = normal scheduling
