"""The leader process: the one swarm member that knows the goal (paper section IV-D).

It publishes its pose like any agent (its communication neighbours are attracted to it
through the static links) and runs law (11) toward its goal, or stays still (stationary).
Imports ``swarm`` only; ``node`` is the only module that touches zenoh.
"""
