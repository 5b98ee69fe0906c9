"""Analysis tools: the chattering comparison (compare), delay studies (delays), parameter sweeps
(sweep*), the benchmark (bench*, with the lockstep floor of floor.py) and the soaks."""
