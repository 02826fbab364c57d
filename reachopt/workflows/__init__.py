"""End-to-end jobs built on every stage below: certifying run directories, comparing verifiers, named problems.

Modules: [certify_run][reachopt.workflows.certify_run] (certificates of run directories and their re-check),
[compare][reachopt.workflows.compare] (cross-checking verifiers), [reach_problems][reachopt.workflows.reach_problems]
(preset systems with default policies and initial sets, for the command line).
"""
