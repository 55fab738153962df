"""Workers: one attempt's loop, the process pool and its signals, database faults, and Slurm tasks."""
