"""What runs the paper: the command-line front ends (cli), a train run (plan -> driver, with
progress, signals, references and rundir), the seed runner (runner, one method per phase; row_fns,
programs, phase_checkpoints, nonfinite, preflight, hooks), devices and the row layout (sharding),
checkpoint, sweep, the run-directory format (results), saved agents, ``shwm-evaluate`` (evaluate)
and the user-facing policy, and the experiments behind Tables 3-5; errors (fail and the run's
exceptions)."""
