"""The public API: REST and WebSocket for positions, occupancy and guidance (FastAPI)."""
