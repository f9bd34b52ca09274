"""Simulated UR5e backend: kinematic, paced by the host clock."""
