"""Figures and animations (matplotlib only here, never inside jit): the paper's figures in
`paper_figures`, the studies' in `study_figures`, their shared style in `style`."""

from jaxnmpc.plotting.paper_figures import (
    animate,
    avoidance,
    coordinates,
    joints,
    manipulability,
    predictions,
    predictor_accuracy,
    scene,
    tip_paths,
    tracking,
    training_time,
)
from jaxnmpc.plotting.study_figures import (
    benchmark,
    clearance_runs,
    distribution,
    elasticities,
    error_estimate,
    heatmap,
    horizons,
    pareto,
    tuning,
)

__all__ = ["animate", "avoidance", "benchmark", "clearance_runs", "coordinates", "distribution",
           "elasticities", "error_estimate", "heatmap", "horizons", "joints", "manipulability",
           "pareto", "predictions", "predictor_accuracy", "scene", "tip_paths", "tracking",
           "training_time", "tuning"]
