"""Real UR5e backend over RTDE (the ``ur-rtde`` package, installed with the ``robot`` extra)."""
