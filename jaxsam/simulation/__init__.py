"""Seeded worlds, vehicles and sensors (a ``key`` is always the first argument).

- :mod:`~jaxsam.simulation.two_vehicles`: P and Q on a waypoint circuit of point landmarks
  (paper Fig. 5-8); :mod:`~jaxsam.simulation.bailey`, :mod:`~jaxsam.simulation.huang`:
  the EKF SLAM consistency scenarios; :mod:`~jaxsam.simulation.association`: spurious
  rendezvous and landmark association;
- :mod:`~jaxsam.simulation.terrain`: 2.5D terrains and ray casting;
  :mod:`~jaxsam.simulation.scans`: tilted laser scans; :mod:`~jaxsam.simulation.vertical`:
  the suspended vehicle, IMU and odometry;
- :mod:`~jaxsam.simulation.traversability`: the road world of the traversability
  experiment (scenarios, true cell classes, vehicles with lasers and the vertical EKF);
  :mod:`~jaxsam.simulation.road_csam`: its horizontal sensors and C-SAM.

Submodules are imported on use (``from jaxsam.simulation import terrain``).
"""
