"""Evaluation: trajectories against ground truth (evo ATE/RPE, Zhou et al.'s snippet ATE, the KITTI
devkit metric and the kitti-odom-eval toolbox's protocols, TUM's RPE), depth on the Eigen protocol,
reports, plots and tables over several runs.  Knows trajectories, not networks."""
import logging

from .ate import (
    ALIGN_MODES,
    EvoPair,
    align_pair,
    ape_result,
    associate,
    ate,
    ate_errors,
    collinear_alignment,
    rpe,
    umeyama_fit,
)
from .depth import (
    METRIC_KEYS,
    depth_metrics,
    evaluate_depth_dirs,
    garg_crop_mask,
    image_depth_errors,
    match_depth_files,
)
from .kitti_metric import (
    DEVKIT_ALIGN,
    KITTI_ALIGN_MODES,
    ODOM_EVAL_ALIGN,
    kitti_metric,
    kitti_metric_pair,
    kitti_metric_poses,
    odom_eval_pair,
    path_distances,
    protocol_name,
    segment_errors,
)
from .plots import (
    error_over_distance_figure,
    plot_error_over_distance,
    plot_top_view,
    runs_top_view_figure,
    save_figure,
    top_view_figure,
)
from .report import (
    EstimateEvaluation,
    console_table,
    evaluate,
    evaluate_all,
    evaluate_one,
    format_table,
    render_report_md,
    rpe_label,
    save_ape_results,
    to_json,
    write_json,
    write_report,
)
from .rpe_protocols import RPE_PROTOCOLS, relative_pose_error, rpe_evo, rpe_kitti, rpe_tum
from .snippet import (
    constant_motion_snippets,
    local_snippets,
    mean_motion,
    mean_odometry_snippet_ate,
    snippet_ate,
    snippet_ate_from_snippets,
    snippet_ate_poses,
    snippet_errors,
)
from .table import RunFolder, TableRow, gather_runs, read_run_folder, render_table_csv, render_table_md, write_run_table

logger = logging.getLogger(__name__)

__all__ = [
    "ALIGN_MODES", "EvoPair", "align_pair", "ape_result", "associate", "ate", "ate_errors", "collinear_alignment",
    "rpe", "umeyama_fit",
    "METRIC_KEYS", "depth_metrics", "evaluate_depth_dirs", "garg_crop_mask", "image_depth_errors", "match_depth_files",
    "DEVKIT_ALIGN", "KITTI_ALIGN_MODES", "ODOM_EVAL_ALIGN", "kitti_metric", "kitti_metric_pair", "kitti_metric_poses",
    "odom_eval_pair", "path_distances", "protocol_name", "segment_errors",
    "error_over_distance_figure", "plot_error_over_distance", "plot_top_view", "runs_top_view_figure", "save_figure",
    "top_view_figure",
    "EstimateEvaluation", "console_table", "evaluate", "evaluate_all", "evaluate_one", "format_table",
    "render_report_md", "rpe_label", "save_ape_results", "to_json", "write_json", "write_report",
    "RPE_PROTOCOLS", "relative_pose_error", "rpe_evo", "rpe_kitti", "rpe_tum",
    "constant_motion_snippets", "local_snippets", "mean_motion", "mean_odometry_snippet_ate", "snippet_ate",
    "snippet_ate_from_snippets", "snippet_ate_poses", "snippet_errors",
    "RunFolder", "TableRow", "gather_runs", "read_run_folder", "render_table_csv", "render_table_md", "write_run_table",
]
