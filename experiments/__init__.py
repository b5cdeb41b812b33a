"""Seeded simulation experiments behind docs/results.md (``make experiments``)."""
