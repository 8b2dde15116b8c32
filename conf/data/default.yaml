# DataConfig defaults (egg_agent/data/config.py).
