"""Benchmark campaigns (`soma-bt bench`): many simulated runs, success judged from the true
state, tables and plots beside the paper's Table 1."""
