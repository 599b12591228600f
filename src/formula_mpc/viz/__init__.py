"""Figures: trajectories (paper Fig. 7a), formation error over time (Fig. 7b)."""

from formula_mpc.viz.run_plots import plot_formation_error, plot_trajectory, save_run_plots

__all__ = ["plot_formation_error", "plot_trajectory", "save_run_plots"]
