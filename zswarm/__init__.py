"""The composition root: the ``zswarm`` CLI, process supervision, ``run`` and ``simulate``.

The only package that may import the process packages. Every process it starts is a fresh
interpreter (``python -m agent ...`` through subprocess), never a fork of a process that has
a zenoh session.
"""
