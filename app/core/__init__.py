"""Core shared by every family: errors, config base, run folder, estimator and pipeline bases,
trajectory metrics (evo), consistency (NEES), report engine, progress. Imports no family."""
