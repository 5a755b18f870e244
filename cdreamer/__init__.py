"""The `cdreamer` command: one entry point for every component."""
