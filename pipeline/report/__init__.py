"""Plots, reports and exports, every one reproducible from saved results."""
