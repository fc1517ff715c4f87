"""The world process: kinematics, range sensing, ground truth; and the batch simulator.

Imports ``swarm`` only. ``node`` is the only module that touches zenoh.
"""
