"""The composition root: the ``zswarm`` CLI, process supervision, ``run`` and ``simulate``.

The only package that may import the process packages. Every process it starts is its own
OS process (a fresh interpreter, ``python -m agent ...``, or a child of a fork server that
never opens a zenoh session: :mod:`zswarm.supervise`), never a fork of a process that has one.
"""
