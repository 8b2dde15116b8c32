"""One module per CLI command: each exposes ``run(cfg, run_dir) -> summary dict``."""
