"""Figures: reachable boxes over sampled trajectories, run plots, verifier width comparisons.

matplotlib is imported inside the functions; nothing here picks a backend (only the command line does).
"""
