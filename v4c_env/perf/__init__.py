"""Speed benchmarks behind `v4c perf NAME`: each module has `run() -> dict` and `format_table(dict) -> str`."""
