"""Evaluation of reconstructions against references: camera metrics (RRA/RTA/AUC, ATE/RRE/RTE)
and point-cloud metrics (accuracy, completion, normal consistency)."""
