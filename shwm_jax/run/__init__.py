"""What runs the paper: the command-line front ends (cli), a run (driver), the seed runner
(runner: phases, padding, NaN checks), devices (sharding), checkpoint, sweep, run-directory files
(results), saved agents and the user-facing policy, and the experiments behind Tables 3-5."""
