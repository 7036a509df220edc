"""``cupjax bench``: the command-line face of :mod:`cupjax.benchmarks.controller` (the benchmark
suite lives there; this module only names it for the verb table)."""

from cupjax.benchmarks.controller import SUMMARY, main

__all__ = ["SUMMARY", "main"]
