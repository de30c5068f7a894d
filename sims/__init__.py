"""Scenarios, the closed-loop simulator, metrics, figures and the command line."""
