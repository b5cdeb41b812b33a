"""Limits on a record that the engine refuses beyond, in a module without imports, so that
the service's settings and the dataset reader can state them without loading numpy and the
engine (re-exported by :mod:`service.detection.pipeline`)."""

#: largest sample magnitude of a record [m/s²] (about 10,000 g, beyond the range of any bogie
#: or axle-box accelerometer: such a sample is a sensor fault). Larger ones had been taken in
#: up to the float32 range, where the CWT overflows: every later S.I. was NaN, which never
#: exceeds a limit, so the charts went silent.
MAX_ABS_ACCEL_M_S2 = 1e5
#: highest sampling rate of a record [Hz] (the service takes at most 100 kHz): the decimation
#: to the working rate is sized by it, and 1e15 Hz had asked for 7 PiB
MAX_SAMPLE_RATE_HZ = 1e6
