"""ctr_common: the library of the CTR steering system (physics, control, vision, bus, telemetry).

No process logic lives here; the services in ``services/`` wire these pieces together.
"""

__version__ = "0.1.0"
