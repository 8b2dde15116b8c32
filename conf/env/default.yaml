# EnvConfig defaults (envs/config.py): the paper's task in simulation.
