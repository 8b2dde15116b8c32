"""``python -m egg_agent COMMAND [hydra overrides]`` (:mod:`egg_agent.cli`)."""

from egg_agent.cli import main

main()
