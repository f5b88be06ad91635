"""Benchmarks run by ``livepose bench <name>``: one module per benchmark, each with
``main(argv) -> int`` printing a readable table and, as its last line, one JSON object."""
