"""scourwatch: drive-by scour monitoring of railway bridges.

This tiny package is only the composition root of the command line: it joins the
commands of the simulator (the external party) and of the monitoring service into
one ``scourwatch`` program. Neither side imports the other.
"""

__version__ = "0.1.0"
