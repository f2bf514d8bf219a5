"""The `helrr` command line: one entry point that gathers the commands of `controller` and `backend`."""
