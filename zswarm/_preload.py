"""What the fork server imports once, before it forks any agent (zswarm.supervise).

Imported only by that server: every module an agent or the leader loads, so that a forked
child starts with them in place (shared copy-on-write with the server and its siblings), then
``gc.freeze()`` so that the collector never writes to those objects' pages and the sharing
lasts. Nothing here opens a zenoh session or starts a thread: the children fork from a process
that has never touched the network (zenoh's fork pitfall is a session inherited across fork).
"""

import gc

import setproctitle  # noqa: F401

import agent.__main__  # noqa: F401
import leader.__main__  # noqa: F401
import zswarm.supervise  # noqa: F401

gc.freeze()
