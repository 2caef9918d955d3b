"""The simulation core: scenario, field, GP belief, metric, records. Pure numpy/scipy: no bus,
no torch."""
