"""The external party of a blind test: finite-element vehicle–track–bridge models,
vehicle populations, scour scenarios and noise, writing ``scour-events/1`` datasets."""
