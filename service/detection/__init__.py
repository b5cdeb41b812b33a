"""The functional core of scour detection: numpy/scipy/PyWavelets only."""
