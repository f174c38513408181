"""Benchmarks for `python -m demo bench`: one module per area exposing run(quick) -> dict and markdown(result)."""
