# TrainConfig defaults (egg_agent/config.py): the paper's epochs.
