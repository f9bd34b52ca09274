"""The robot bridge: a 2 ms UR5e joint-velocity loop behind Zenoh.

``kinematics`` (camera pose and Jacobian), ``safety`` (pure limit functions),
``loop`` (the fixed-period loop that owns the robot), ``service`` (Zenoh
wiring), ``config`` (settings and the backend registry), ``backend`` (the
abstract robot), and one folder per backend with its ``config`` and
``backend``: ``sim`` (simulated UR5e) and ``ur_rtde`` (real UR5e over RTDE).
"""
