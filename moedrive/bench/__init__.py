"""``moedrive bench``: performance benchmarks reported as ratios against a baseline measured in the same run.

See :mod:`moedrive.bench.cli` for the suites and docs/performance.md for the latest table.
"""
