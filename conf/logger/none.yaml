# No experiment logger (metrics.json and tables.md are still written).
