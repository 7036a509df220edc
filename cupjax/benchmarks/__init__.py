"""Benchmark suites (``cupjax bench`` runs :mod:`cupjax.benchmarks.controller`)."""
