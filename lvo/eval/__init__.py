"""Evaluation: trajectories against ground truth (evo ATE/RPE, Zhou et al.'s snippet ATE, the KITTI
devkit metric), depth on the Eigen protocol, reports and plots.  Knows trajectories, not networks."""
from .ate import ALIGN_MODES, EvoPair, align_pair, ape_result, associate, ate, ate_errors, rpe
from .depth import METRIC_KEYS, depth_metrics, evaluate_depth_dirs, garg_crop_mask, image_depth_errors, match_depth_files
from .kitti_metric import kitti_metric, kitti_metric_poses, path_distances, segment_errors
from .plots import (error_over_distance_figure, plot_error_over_distance, plot_top_view, save_figure,
                    top_view_figure)
from .report import (EstimateEvaluation, console_table, evaluate, evaluate_all, evaluate_one, format_table,
                     render_report_md, save_ape_results, to_json, write_json, write_report)
from .snippet import (constant_motion_snippets, local_snippets, mean_motion, mean_odometry_snippet_ate,
                      snippet_ate, snippet_ate_from_snippets, snippet_ate_poses, snippet_errors)

__all__ = [
    "ALIGN_MODES", "EvoPair", "align_pair", "ape_result", "associate", "ate", "ate_errors", "rpe",
    "METRIC_KEYS", "depth_metrics", "evaluate_depth_dirs", "garg_crop_mask", "image_depth_errors", "match_depth_files",
    "kitti_metric", "kitti_metric_poses", "path_distances", "segment_errors",
    "error_over_distance_figure", "plot_error_over_distance", "plot_top_view", "save_figure", "top_view_figure",
    "EstimateEvaluation", "console_table", "evaluate", "evaluate_all", "evaluate_one", "format_table", "render_report_md",
    "save_ape_results", "to_json", "write_json", "write_report",
    "constant_motion_snippets", "local_snippets", "mean_motion", "mean_odometry_snippet_ate", "snippet_ate",
    "snippet_ate_from_snippets", "snippet_ate_poses", "snippet_errors",
]
