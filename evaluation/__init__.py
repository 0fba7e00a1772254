"""evaluation: rollouts, metrics, comparison tables, plots, and the ``vfp`` CLI."""
