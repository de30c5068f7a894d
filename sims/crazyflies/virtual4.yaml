# Four virtual Crazyflies at the starts of swap4 (the estimators are reset there).
# Serve them with: sqp-formation virtual-crazyflie --count 4 --port 19850
robots:
  cf0:
    uri: udp://127.0.0.1:19850
    robot: 0
    initial_position: [3.500, 0.030, 0.0]
    initial_yaw_deg: 180.0
  cf1:
    uri: udp://127.0.0.1:19851
    robot: 1
    initial_position: [0.030, 3.500, 0.0]
    initial_yaw_deg: -90.0
  cf2:
    uri: udp://127.0.0.1:19852
    robot: 2
    initial_position: [-3.500, -0.030, 0.0]
    initial_yaw_deg: 0.0
  cf3:
    uri: udp://127.0.0.1:19853
    robot: 3
    initial_position: [-0.030, -3.500, 0.0]
    initial_yaw_deg: 90.0
