# Two virtual Crazyflies at the starts of narrow_passage (the estimators are reset there).
# Serve them with: sqp-formation virtual-crazyflie --count 2 --port 19850
robots:
  cf0:
    uri: udp://127.0.0.1:19850
    robot: 0
    initial_position: [-3.000, 0.300, 0.0]
    initial_yaw_deg: 0.0
  cf1:
    uri: udp://127.0.0.1:19851
    robot: 1
    initial_position: [3.000, -0.300, 0.0]
    initial_yaw_deg: 180.0
