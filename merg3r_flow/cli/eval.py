"""``merg3r eval WORKSPACE --reference PATH``: score a reconstruction against a reference."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from merg3r_flow.cli.workspace_arg import WorkspaceArgument, WorkspaceOption, workspace_of
from merg3r_flow.errors import InputError, UserError

if TYPE_CHECKING:
    from merg3r_flow.eval.evaluate import EvalResult


def _format(value: float | None, digits: int = 4) -> str:
    return "-" if value is None else f"{value:.{digits}g}"


def print_result_table(result: EvalResult) -> None:
    """Print an :class:`~merg3r_flow.eval.evaluate.EvalResult` as a rich table."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"merg3r eval vs {result.reference_path} ({result.reference_source})")
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_row(
        "registered",
        f"{result.num_registered}/{result.num_reference_images} "
        f"({100 * result.registered_fraction:.1f}%)",
    )
    cams = result.cameras
    for key, value in {**cams.rra, **cams.rta, **cams.auc}.items():
        table.add_row(f"{key} (%)", f"{value:.2f}")
    if cams.trajectory is not None:
        tr = cams.trajectory
        table.add_row("ATE (RMSE)", _format(tr.ate))
        table.add_row("RTE (RMSE)", _format(tr.rte))
        table.add_row("RRE (RMSE, deg)", _format(tr.rre))
        table.add_row("Sim(3) scale", _format(tr.sim3_scale))
    elif cams.trajectory_note:
        table.add_row("ATE/RTE/RRE", cams.trajectory_note)
    if result.points is not None:
        p = result.points
        table.add_row(
            "Acc. mean / median", f"{_format(p.accuracy_mean)} / {_format(p.accuracy_median)}"
        )
        table.add_row(
            "Comp. mean / median", f"{_format(p.completion_mean)} / {_format(p.completion_median)}"
        )
        table.add_row(
            "N.C. mean / median",
            f"{_format(p.normal_consistency_mean)} / {_format(p.normal_consistency_median)}",
        )
        table.add_row("ICP", "yes" if result.icp_used else "no")
    Console(highlight=False).print(table)


def eval_command(
    workspace: WorkspaceArgument = None,
    workspace_opt: WorkspaceOption = None,
    *,
    reference: Annotated[
        Path,
        typer.Option(
            "--reference",
            "-r",
            help="reference: dataset folder (gt/), synthetic dataset, COLMAP model or "
            "transforms.json",
        ),
    ],
    prediction: Annotated[
        Path | None,
        typer.Option(
            "--prediction",
            "-p",
            help="predicted COLMAP model folder (default: the workspace's export/sparse "
            "model, else its aligned cameras)",
        ),
    ] = None,
    points: Annotated[
        Path | None,
        typer.Option("--points", help="predicted point cloud PLY (in the prediction's frame)"),
    ] = None,
    icp: Annotated[
        bool, typer.Option("--icp/--no-icp", help="refine the point alignment with ICP")
    ] = False,
    icp_max_distance: Annotated[
        float | None,
        typer.Option(help="ICP correspondence distance, reference units (default 5% of bbox)"),
    ] = None,
    thresholds: Annotated[
        str, typer.Option(help="comma-separated RRA/RTA thresholds in degrees")
    ] = "5,15,30",
    auc_max: Annotated[int, typer.Option(help="AUC@T upper threshold in degrees")] = 30,
    signed_translation: Annotated[
        bool,
        typer.Option(
            "--signed-translation",
            help="count a reversed relative translation as 180 deg (default: sign-free)",
        ),
    ] = False,
) -> None:
    """Score predicted cameras (and points) against reference cameras.

    Writes WORKSPACE/eval/metrics.json (RRA/RTA@t, AUC, ATE/RTE/RRE after Sim(3) alignment,
    point-cloud accuracy/completion/normal consistency, and the exact protocol) and prints a
    table. Reference images missing from the prediction count as failures.
    """
    from merg3r_flow.eval.evaluate import EvalOptions, evaluate, write_metrics_json
    from merg3r_flow.io.colmap import read_colmap_model
    from merg3r_flow.io.ply import read_ply
    from merg3r_flow.io.reference import find_colmap_model, load_reference

    workspace = workspace_of("eval", workspace, workspace_opt)
    if not workspace.is_dir():
        raise UserError(f"{workspace}: no such workspace directory")
    try:
        thr = [float(x) for x in thresholds.split(",") if x.strip()]
    except ValueError as exc:
        raise UserError(f"--thresholds {thresholds!r}: expected numbers like 5,15,30") from exc
    if not thr or any(t <= 0 for t in thr):
        raise UserError(f"--thresholds {thresholds!r}: need positive degrees like 5,15,30")
    if auc_max < 1:
        raise UserError(f"--auc-max {auc_max}: must be at least 1 degree")
    if icp_max_distance is not None and icp_max_distance <= 0:
        raise UserError(f"--icp-max-distance {icp_max_distance}: must be positive")

    if prediction is None:
        from merg3r_flow.results import workspace_cameras

        predicted, _source = workspace_cameras(workspace)
    else:
        model = find_colmap_model(Path(prediction))
        if model is None:
            raise InputError(
                f"{prediction}: no COLMAP model (cameras/images .txt or .bin, or sparse/0)"
            )
        predicted, _ = read_colmap_model(model)
    ref = load_reference(Path(reference))

    pred_points = pred_normals = None
    if points is not None:
        cloud = read_ply(Path(points))
        pred_points = cloud["xyz"]
        pred_normals = cloud.get("normals")
        if ref.points is None:
            raise InputError(
                f"{reference}: reference has no point cloud; drop --points or use a reference "
                "with points (gt/points.ply or COLMAP points3D)"
            )
    options = EvalOptions(
        thresholds=thr,
        auc_max_threshold=auc_max,
        translation_ambiguity=not signed_translation,
        icp=icp,
        icp_max_distance=icp_max_distance,
    )
    result = evaluate(
        ref, predicted, pred_points=pred_points, pred_normals=pred_normals, options=options
    )
    write_metrics_json(workspace / "eval" / "metrics.json", result)
    print_result_table(result)
