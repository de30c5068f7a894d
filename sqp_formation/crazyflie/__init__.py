"""Crazyflie quadrotors as the plant of the formation controllers.

``swarm_file`` reads a crazyswarm2-style ``crazyflies.yaml``; ``units`` converts between
the controller's model (rad, rad/s) and the Crazyflie's (degrees, degrees/s);
``cflib_adapter`` is the one module that imports cflib (GPLv3, the optional extra
``sqp-formation[crazyflie]``) and is imported only when a swarm is flown. Importing this
package never imports cflib.
"""
