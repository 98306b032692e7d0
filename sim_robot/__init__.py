"""The PyBullet Franka Panda driver, its scenes and tasks, and data collection."""
