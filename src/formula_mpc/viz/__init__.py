"""Figures: trajectories (paper Fig. 7a), formation error over time (Fig. 7b), speeds with
the deadlock resolver's active intervals (Fig. 8); animations of a run folder."""

from formula_mpc.viz.animate import animate_run
from formula_mpc.viz.run_plots import (
    plot_formation_error,
    plot_speeds,
    plot_trajectory,
    save_run_plots,
)

__all__ = [
    "animate_run",
    "plot_formation_error",
    "plot_speeds",
    "plot_trajectory",
    "save_run_plots",
]
