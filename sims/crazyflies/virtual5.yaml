# Five virtual Crazyflies at the starts of pentagon (the estimators are reset there).
# Serve them with: sqp-formation virtual-crazyflie --count 5 --port 19850
robots:
  cf0:
    uri: udp://127.0.0.1:19850
    robot: 0
    initial_position: [-3.089, -0.691, 0.0]
    initial_yaw_deg: 0.0
  cf1:
    uri: udp://127.0.0.1:19851
    robot: 1
    initial_position: [-4.877, -1.450, 0.0]
    initial_yaw_deg: 0.0
  cf2:
    uri: udp://127.0.0.1:19852
    robot: 2
    initial_position: [-2.560, 1.238, 0.0]
    initial_yaw_deg: 0.0
  cf3:
    uri: udp://127.0.0.1:19853
    robot: 3
    initial_position: [-2.552, -1.492, 0.0]
    initial_yaw_deg: 0.0
  cf4:
    uri: udp://127.0.0.1:19854
    robot: 4
    initial_position: [-2.410, 0.124, 0.0]
    initial_yaw_deg: 0.0
