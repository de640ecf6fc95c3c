"""Training data (readers, planner, renderers, procedural violinist), training, evaluation."""
