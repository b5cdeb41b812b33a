"""The operator dashboard (issue 6): HTML pages, figure data routes and the vendored uPlot."""

from service.dashboard.routes import mount_dashboard

__all__ = ["mount_dashboard"]
