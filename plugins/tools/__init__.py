"""Command-line tools: trainers, studies, benchmarks, the feed scorer."""
