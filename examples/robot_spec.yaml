# Dataset spec of the robot_sim worked example (examples/README.md): what a bag of
# /odom, /goal, /robot/status and /cmd_vel means as a transitions data set.
fields:                      # named field paths, for the expressions below
  x: /odom.pose.pose.position.x
  y: /odom.pose.pose.position.y
  qz: /odom.pose.pose.orientation.z
  qw: /odom.pose.pose.orientation.w
  goal_x: /goal.point.x
  goal_y: /goal.point.y
observation:                 # field paths, field names, or {name: expression}
  - distance: hypot(goal_x - x, goal_y - y)
  - bearing: wrap(atan2(goal_y - y, goal_x - x) - 2 * atan2(qz, qw))
action:
  field: /cmd_vel.angular.z  # the command the robot was driven by
  bins: [-2.0, 0.0, 2.0]     # discrete action i = the nearest of these turn rates
  fixed: {linear.x: 0.5}     # the rest of each command when the policy is served
reward:
  field: /robot/status.data[2]   # summed over the messages of each step
episodes:
  field: /robot/status.data[0]   # the episode id: a new value starts an episode
  terminated: /robot/status.data[3]
sampling:
  per_action: true           # one step per /cmd_vel message
