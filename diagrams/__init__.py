"""Scenarios as data, the builders that wire `systems` into Drake diagrams,
metrics, plots and the `formation` command line."""
