"""The motor side: driver safety (limits, speed, watchdog), the one driver loop, the ``sim``
and ``serial`` axes backends (``read()`` / ``write()``), the board's serial protocol
(docs/serial-protocol.md) and a firmware emulator that serves it on a pseudo-terminal."""
