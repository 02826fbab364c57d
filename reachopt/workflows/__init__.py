"""End-to-end jobs built on every stage below: certifying run directories, comparing verifiers, named problems.

Modules: [certify_run][reachopt.workflows.certify_run] (certificates of run directories),
[certificate_check][reachopt.workflows.certificate_check] (their independent re-check, field by field:
[certificate_fields][reachopt.workflows.certificate_fields]),
[compare][reachopt.workflows.compare] (cross-checking verifiers), [reach_problems][reachopt.workflows.reach_problems]
(preset systems with default policies and initial sets, for the command line),
[arch_comp][reachopt.workflows.arch_comp] (the ARCH-COMP AINNCS suite and TOML problem files: falsification,
verification with splitting of X_0, the report).
"""
