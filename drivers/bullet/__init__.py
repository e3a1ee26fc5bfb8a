"""The PyBullet implementation of the robot driver: KUKA iiwa model, IK, gripper, driver peer.

May import: `drivers` (the core), `cell.bus`, `cell.config`, `cell.geometry`, `sim`
(the world it drives) and PyBullet.
"""
