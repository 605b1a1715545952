"""Workflow files shipped with merg3r-flow (installed as ``merg3r_flow.workflows``).

``make/stages.mk`` holds the Make rules of the stages; ``slurm/*.sh.tmpl`` the job-script
templates of ``merg3r slurm submit``. This package has no code: it makes the files available
to an installed ``merg3r`` through :mod:`importlib.resources`.
"""
