"""The agent's side of the simulation core: intent, the planner interface, lazy fusion and the
in-process team engine."""
