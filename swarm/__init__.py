"""zswarm's shared leaf package.

Layering: ``swarm`` imports numpy, msgspec and zenoh only, never a sibling package.
``agent``, ``leader``, ``world`` and ``observer`` import ``swarm`` and never each other;
``zswarm`` is the composition root and may import everything. ``tests/test_layering.py``
enforces this.

Modules: ``msgs`` and ``codec`` (wire messages), ``keys`` (every key expression), ``potentials``
and ``control`` (the paper's maths), ``graph``, ``scenario``, ``metrics``, ``bus`` (zenoh config),
``drops`` (counted, rate-limited rejects), ``lifecycle`` (signals, parent watch).
"""
