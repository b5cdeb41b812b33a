"""HTTP routers of the monitoring service: thin, validate, call, map errors."""
