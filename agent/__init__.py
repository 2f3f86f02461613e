"""The per-robot process: control laws, observers, the agent loop and the wire contract."""
