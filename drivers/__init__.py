"""Robot and camera interfaces, the PyBullet KUKA driver and Ruckig motion."""
