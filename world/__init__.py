"""Kinematics, sensing, scenarios, the recorder and the world process."""
