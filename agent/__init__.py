"""The agent process: one robot's controller, law (5).

It knows only its id, its communication set N_i, the potential and its gains. Imports
``swarm`` only (never rerun or scipy); ``node`` is the only module that touches zenoh.
"""
