"""`scope eval`: policies through the real pipeline on annotated sequences, their metrics, tables and plots."""
