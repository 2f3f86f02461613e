"""Command line, launcher, in-process reference and run-folder tools."""
