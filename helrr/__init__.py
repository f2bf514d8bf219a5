"""The `helrr` command line: one entry point gathering the commands of every package."""
