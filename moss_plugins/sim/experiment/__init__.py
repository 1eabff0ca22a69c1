"""Experiment statistics (stats) and report tables/plots (report) for evaluation results."""
