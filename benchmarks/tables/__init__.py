"""The paper-tables harness (benchmarks/paper_tables.py): state, service runs, baselines, rendering."""
