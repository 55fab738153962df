"""Training one job: building and loading the agent, the callbacks, evaluation, and run_job."""
