"""What the processes share: the Zenoh bus and its keys, versioned messages, clocks, the typed
deploy configuration, the service base, the run log, Rerun telemetry and recordings
(docs/architecture.md)."""
