"""SLURM job arrays for a workspace: a front job, one array task per subset, a dependent tail.

``merg3r slurm submit W`` splits the pipeline around its fanned-out stage (``infer-subset``):

- front: the stages before it (embed, order, partition), one job;
- array: the fanned stage, one array task per stale or failed unit (``--array=3,7``);
- tail: every stage after it, one job with ``--dependency=afterok:<array>``.

The number of units is known only once partition is fresh, so when it is not, only the front job
is submitted, and its last step (``merg3r slurm submit W --after-front``) submits the array and
the tail from inside the job. Job scripts are rendered from the templates in ``workflows/slurm/``
into ``W/slurm/``; submissions are recorded in ``W/slurm/jobs.json``.

Modules: ``options`` (the typed options), ``scripts`` (templates and rendering), ``submit``
(plan and sbatch), ``state`` (the job record, squeue polling, per-unit state).
"""

from __future__ import annotations
